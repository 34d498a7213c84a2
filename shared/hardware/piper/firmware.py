"""PiPER firmware profiles: what the MIT torque field means on each firmware, in one place.

The arm's firmware (read with frame 0x4AF, e.g. ``"S-V1.8-2"``) decides two
conversions between the wire and the joint:

* ``mit_torque_scale[j]``: the joint torque the arm executes per N·m sent in
  the MIT ``t_ref`` field. On firmware S-V1.8-2 and older the master controller
  passes the torque to joints 1-3 unscaled while their drivers apply a factor 4
  (piper_sdk ``asserts/Q&A.MD`` §3.1: "the actual torque the motor executes is
  4 times the input value"; pyAgxArm ``docs/piper/firmware_reference.md``: the
  SDK divides by b = 4 on J1-3 before encoding).
* ``effort_scale[j]``: multiply the effort reported in 0x251-0x256 (current x
  1.18125 or x 0.95844, in 0.001 N·m) by this to get joint torque. On S-V1.8-2
  and older, joints 1-3 report a quarter of the joint torque (Q&A.MD §3.2:
  "J1-3 = effort * 4; J4-6 = effort").

The drivers work in true joint units everywhere: :class:`~.driver.PiperArm`
divides a joint torque by ``mit_torque_scale`` before encoding and multiplies the
reported effort by ``effort_scale``. With that, eq. (1) of the paper,
``tau_ff = -(tau_fol - g(q_fol)) s + g(q_lead)``, holds exactly in joint N·m.
The appendix's "gravity scaling 1/4 on joints 1-3" is this same firmware
conversion done by hand: the authors' code worked in raw wire units on S-V1.8-2
firmware, where the raw effort is ``tau/4`` and a raw torque ``t`` executes as
``4 t``; writing eq. (1) in raw units gives ``tau_ff_raw = -(tau_raw - g/4) s +
g(q_lead)/4``, i.e. eq. (1) in joint units divided by 4, which the firmware
multiplies back by 4. So the station must *not* apply the 1/4 again when the
driver already converts.

The registry :data:`PROFILES` is keyed by version ranges; :func:`profile_for`
looks one up. S-V1.8-8 and newer changed the MIT frame (12-bit ``t_ff`` over
±16 N·m, no CRC) in a layout this project could not confirm, so that profile is
``trusted=False`` and the driver refuses MIT on it unless told to trust the
documented guess (``trust_unconfirmed_mit=True``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ...errors import DeviceError

#: MIT control frames 0x15A-0x15F exist from this firmware on (can_id.py: "基于V1.5-2版本后").
MIT_MIN_VERSION = (1, 5, 2)


class FirmwareVersionError(DeviceError, ValueError):
    """A firmware version string that is not of the form ``S-V<major>.<minor>-<patch>``."""


@dataclass(frozen=True)
class FirmwareProfile:
    """How one range of PiPER firmware scales and packs MIT torque and reports effort."""

    name: str
    mit_torque_scale: tuple[float, ...]
    mit_t_range_nm: float
    mit_t_bits: int
    mit_crc: bool
    effort_scale: tuple[float, ...]
    trusted: bool
    reason: str


LEGACY_X4 = FirmwareProfile(
    name="S-V1.8-2 and older",
    mit_torque_scale=(4.0, 4.0, 4.0, 1.0, 1.0, 1.0),
    mit_t_range_nm=8.0,
    mit_t_bits=8,
    mit_crc=True,
    effort_scale=(4.0, 4.0, 4.0, 1.0, 1.0, 1.0),
    trusted=True,
    reason=(
        "J1-3 execute 4x the sent MIT torque (piper_sdk asserts/Q&A.MD §3.1; pyAgxArm firmware_reference.md: "
        "'DEFAULT' firmware, SDK divides by b=4 into the ±8 N·m 8-bit field, so J1-3 reach ±32 N·m) and report "
        "a quarter of their torque as effort (Q&A.MD §3.2: 'J1-3 = effort * 4'). J4-6 are 1:1 (pyAgxArm quotes "
        "an extra SDK coefficient c≈0.813 on J4-6 that it applies itself; it is not a firmware scale)."
    ),
)

V183_TO_V187 = FirmwareProfile(
    name="S-V1.8-3 to S-V1.8-7",
    mit_torque_scale=(1.0,) * 6,
    mit_t_range_nm=8.0,
    mit_t_bits=8,
    mit_crc=True,
    effort_scale=(1.0,) * 6,
    trusted=True,
    reason=(
        "All joints ±8 N·m in the 8-bit field with CRC; the master controller applies the J1-3 coefficient itself, "
        "so the sent value is the joint torque (pyAgxArm docs/piper/firmware_reference.md). The x4 effort rule of "
        "Q&A.MD §3.2 is stated for <= 1.8-2 only."
    ),
)

V188_PLUS = FirmwareProfile(
    name="S-V1.8-8 and newer",
    mit_torque_scale=(1.0,) * 6,
    mit_t_range_nm=16.0,
    mit_t_bits=12,
    mit_crc=False,
    effort_scale=(1.0,) * 6,
    trusted=False,
    reason=(
        "12-bit t_ff over ±16 N·m and no CRC, 'bytes 6-7 carry t_ff' (pyAgxArm docs/piper/firmware_reference.md); "
        "the exact bit layout (pyAgxArm drivers/piper/versions/v188/parser.py) is [UNCONFIRMED], and so is the "
        "0x2A1 status layout (ArmMsgFeedbackStatusV188, MIT mode_feed 0x06). MIT is refused unless trusted."
    ),
)

#: (lowest version, highest version, profile), inclusive, in order.
PROFILES: tuple[tuple[tuple[int, int, int], tuple[int, int, int], FirmwareProfile], ...] = (
    ((0, 0, 0), (1, 8, 2), LEGACY_X4),
    ((1, 8, 3), (1, 8, 7), V183_TO_V187),
    ((1, 8, 8), (999, 999, 999), V188_PLUS),
)

_VERSION_RE = re.compile(r"S-V(\d{1,3})\.(\d{1,3})-(\d{1,3})")


def parse_version(text: str) -> tuple[int, int, int]:
    """``"S-V1.8-2"`` -> ``(1, 8, 2)``; the string may carry text around it (the 0x4AF reply does)."""
    m = _VERSION_RE.search(text)
    if m is None:
        raise FirmwareVersionError(
            f"not a PiPER firmware version: {text[:40]!r} (expected the form 'S-V1.8-2', as read from frame 0x4AF)"
        )
    return (int(m.group(1)), int(m.group(2)), int(m.group(3)))


def format_version(version: tuple[int, int, int]) -> str:
    return f"S-V{version[0]}.{version[1]}-{version[2]}"


def profile_for(version: str) -> FirmwareProfile:
    """The profile of a firmware version string (registry lookup by version range)."""
    v = parse_version(version)
    for lo, hi, profile in PROFILES:
        if lo <= v <= hi:
            return profile
    raise FirmwareVersionError(f"no firmware profile covers {format_version(v)}")


def mit_supported(version: str) -> bool:
    """MIT frames 0x15A-0x15F need firmware S-V1.5-2 or newer."""
    return parse_version(version) >= MIT_MIN_VERSION


def joint_tau_limits_nm(profile: FirmwareProfile) -> np.ndarray:
    """(6,) the largest joint torque the MIT field can express per joint: range x scale."""
    out: np.ndarray = profile.mit_t_range_nm * np.asarray(profile.mit_torque_scale, dtype=np.float64)
    return out


#: Added before truncating to a code, in every MIT quantiser (this one, protocol.encode_mit and
#: protocol.encode_mit_batch): a value that already is a code's exact value stays on that code despite float
#: rounding, so quantising twice (reflection, then the driver) never loses a step.
MIT_CODE_EPS = 1e-9
_CODE_EPS = MIT_CODE_EPS


def _quantize_wire(x: np.ndarray, lo: float, hi: float, bits: int) -> np.ndarray:
    """Clamp, then quantise the way piper_sdk's FloatToUint does (truncation), returning the unsigned codes.

    ``_CODE_EPS`` keeps a value that is already a code's exact value on that code despite float rounding, so
    quantising twice (reflection, then the driver) never loses a step.
    """
    span = hi - lo
    levels = float((1 << bits) - 1)
    u: np.ndarray = np.floor((np.clip(x, lo, hi) - lo) * levels / span + _CODE_EPS).astype(np.int64)
    out: np.ndarray = np.clip(u, 0, (1 << bits) - 1)
    return out


def quantize_mit_torque(tau_joint_nm: np.ndarray, profile: FirmwareProfile) -> tuple[np.ndarray, np.ndarray]:
    """(joint torque actually representable after clamp + quantisation, clamped mask), per joint."""
    scale = np.asarray(profile.mit_torque_scale, dtype=np.float64)
    wire = np.asarray(tau_joint_nm, dtype=np.float64) / scale
    r = profile.mit_t_range_nm
    clamped: np.ndarray = np.abs(wire) > r
    u = _quantize_wire(wire, -r, r, profile.mit_t_bits)
    wire_q = u * (2.0 * r) / float((1 << profile.mit_t_bits) - 1) - r
    out: np.ndarray = wire_q * scale
    return out, clamped
