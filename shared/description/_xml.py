"""Tiny helpers for writing MJCF with ElementTree: number formatting and common elements."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable

import numpy as np

#: Geom groups: the lidar casts rays against ENV only, so it never sees the robot itself.
ENV_GROUP = 0
ROBOT_GROUP = 1
SITE_GROUP = 4
#: Collision bits: robot geoms (contype 2, conaffinity 1) touch the environment (contype 1,
#: conaffinity 3) but never each other; environment geoms touch each other and the robot.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
ENV_CONTYPE, ENV_CONAFFINITY = 1, 3


def num(x: float) -> str:
    """Compact, round-trip-safe enough (1e-9) number text."""
    v = float(x)
    if v == 0.0:
        return "0"
    return f"{v:.10g}"


def vec(values: Iterable[float] | np.ndarray) -> str:
    return " ".join(num(v) for v in np.asarray(list(values) if not isinstance(values, np.ndarray) else values).ravel())


def sub(parent: ET.Element, tag: str, **attrs: object) -> ET.Element:
    """``ET.SubElement`` with attribute values formatted (tuples/arrays as space-separated numbers)."""
    el = ET.SubElement(parent, tag)
    for key, value in attrs.items():
        if value is None:
            continue
        name = key.rstrip("_").replace("__", ".")
        if isinstance(value, str):
            el.set(name, value)
        elif isinstance(value, bool):
            el.set(name, "true" if value else "false")
        elif isinstance(value, (int, float, np.floating, np.integer)):
            el.set(name, num(float(value)) if isinstance(value, (float, np.floating)) else str(int(value)))
        else:
            el.set(name, vec(value))  # type: ignore[arg-type]
    return el


def env_box(
    parent: ET.Element,
    name: str,
    centre: tuple[float, float, float],
    half: tuple[float, float, float],
    rgba: tuple[float, float, float, float] = (0.6, 0.55, 0.45, 1.0),
) -> ET.Element:
    """A static environment box (part of the world body): lidar-visible, collides with the robot."""
    return sub(parent, "geom", name=name, type="box", pos=centre, size=half, rgba=rgba, class_="env")


def free_body(
    parent: ET.Element,
    name: str,
    pos: tuple[float, float, float],
    geom: dict[str, object],
    mass_kg: float,
) -> ET.Element:
    """A loose object with a free joint (its inertia follows from its geom and mass)."""
    body = sub(parent, "body", name=name, pos=pos)
    sub(body, "freejoint", name=name)
    sub(body, "geom", name=name, mass=mass_kg, class_="env", **geom)
    return body
