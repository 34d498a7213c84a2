"""Look after a dataset of recorded episodes.

    tripilot episodes list DATASET                 # index, status, length, condition, success, problems
    tripilot episodes show EPISODE                 # metadata, summary, datasets with shapes
    tripilot episodes validate DATASET|EPISODE...  # exit 1 when any episode is malformed
    tripilot episodes delete EPISODE... [--yes]
    tripilot episodes recover DATASET              # turn raw logs left by a killed recorder into episodes
    tripilot episodes export-lerobot DATASET OUT   # LeRobotDataset v3 (parquet + mp4)

EPISODE is a path to an ``episode_NNNNNN.hdf5`` (or a partial ``.tplog``), or DATASET:N.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tripilot.shared.description import CAMERA_NAMES
from tripilot.shared.errors import ConfigError

from .episode import episode_path, list_episodes, read_attrs, validate


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="<action>", required=True)
    ls = sub.add_parser("list", help="one line per episode")
    ls.add_argument("dataset", type=Path)
    ls.add_argument("--json", action="store_true")
    sh = sub.add_parser("show", help="an episode's metadata, summary and datasets")
    sh.add_argument("episode")
    va = sub.add_parser("validate", help="check episodes against the format; exit 1 on any problem")
    va.add_argument("paths", nargs="+")
    de = sub.add_parser("delete", help="delete episodes")
    de.add_argument("episodes", nargs="+")
    de.add_argument("--yes", action="store_true", help="do not ask")
    rc = sub.add_parser("recover", help="convert partial raw logs (a killed recorder's) into episodes")
    rc.add_argument("dataset", type=Path)
    rc.add_argument("--keep-raw", action="store_true", help="keep the raw logs")
    ex = sub.add_parser("export-lerobot", help="export a dataset to LeRobotDataset v3 (parquet + mp4)")
    ex.add_argument("dataset", type=Path)
    ex.add_argument("out", type=Path)
    ex.add_argument("--overwrite", action="store_true")
    ex.add_argument("--include-partial", action="store_true", help="also export episodes with status partial")


def resolve(text: str) -> Path:
    """A path, or DATASET:N."""
    p = Path(text)
    if not p.exists() and ":" in text:
        ds, _, idx = text.rpartition(":")
        if idx.isdigit():
            for suffix in ("hdf5", "tplog"):
                q = episode_path(Path(ds), int(idx), suffix)
                if q.exists():
                    return q
    if not p.exists():
        raise ConfigError(f"no episode at {text} (give a path to episode_NNNNNN.hdf5 or DATASET:N)")
    return p


def _episodes(paths: list[str]) -> list[Path]:
    out: list[Path] = []
    for t in paths:
        p = resolve(t)
        out += [q for _, q in list_episodes(p)] if p.is_dir() else [p]
    return out


def _row(path: Path) -> dict[str, Any]:
    if path.suffix == ".tplog":
        return {"index": path.stem, "path": str(path), "status": "partial (raw log: run `tripilot episodes recover`)"}
    a = read_attrs(path)
    s = a.get("summary", {}) if isinstance(a.get("summary"), dict) else {}
    return {
        "index": a.get("episode_index"),
        "path": str(path),
        "status": a.get("status"),
        "duration_s": round(float(s.get("duration_s", 0.0)), 2),
        "tuples": s.get("tuples"),
        "hz": round(float(s.get("achieved_hz", 0.0)), 1),
        "below_rate": s.get("below_rate"),
        "condition": a.get("condition"),
        "success": a.get("success"),
        "task": a.get("task"),
        "tlx": (a.get("nasa_tlx") or {}).get("raw_tlx") if isinstance(a.get("nasa_tlx"), dict) else None,
        "dropped": sum((s.get("dropped") or {}).values()),
        "late": s.get("late_tuples"),
        "gaps": s.get("gaps"),
    }


def _list(args: argparse.Namespace) -> int:
    if not args.dataset.is_dir():
        raise ConfigError(f"{args.dataset} is not a folder")
    rows = [_row(p) for _, p in list_episodes(args.dataset)]
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
        return 0
    if not rows:
        print(f"{args.dataset}: no episodes")
        return 0
    print(
        f"{'ep':>4} {'status':<10} {'len s':>6} {'tuples':>6} {'Hz':>5} {'condition':<14} {'success':<7} "
        f"{'TLX':>5} {'drop':>5} {'late':>5} {'gaps':>4}"
    )
    for r in rows:
        if "tuples" not in r:
            print(f"{r['index']!s:>4} {r['status']}")
            continue
        flag = "!" if r["below_rate"] else ""
        tlx = f"{r['tlx']:.0f}" if r["tlx"] is not None else "-"
        print(
            f"{r['index']!s:>4} {r['status']!s:<10} {r['duration_s']:>6.1f} {r['tuples']!s:>6} {r['hz']:>4.0f}{flag:1}"
            f"{r['condition']!s:<14} {r['success']!s:<7} {tlx:>5} {r['dropped']:>5} {r['late']!s:>5} {r['gaps']!s:>4}"
        )
    return 0


def _show(args: argparse.Namespace) -> int:
    import h5py

    path = resolve(args.episode)
    if path.suffix == ".tplog":
        print(f"{path}: partial episode (raw log only); `tripilot episodes recover {path.parent}` converts it")
        return 0
    a = read_attrs(path)
    for k in sorted(a):
        v = a[k]
        print(f"{k}: {json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v}")
    print("datasets:")
    with h5py.File(path, "r") as h:

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                print(f"  /{name} {obj.shape} {obj.dtype}")

        h.visititems(visit)
    return 0


def _validate(args: argparse.Namespace) -> int:
    bad = 0
    eps = _episodes(args.paths)
    for p in eps:
        problems = validate(p)
        if problems:
            bad += 1
            print(f"{p}: " + "; ".join(problems))
        else:
            print(f"{p}: ok")
    print(f"{len(eps) - bad}/{len(eps)} episodes valid")
    return 1 if bad else 0


def _delete(args: argparse.Namespace) -> int:
    eps = [resolve(t) for t in args.episodes]
    if not args.yes:
        if not sys.stdin.isatty():
            raise ConfigError("delete: pass --yes to delete without a terminal to confirm on")
        answer = input(f"delete {len(eps)} episode(s): {', '.join(p.name for p in eps)}? [y/N] ")
        if answer.strip().lower() != "y":
            print("nothing deleted")
            return 1
    for p in eps:
        p.unlink()
        p.with_suffix(".raw").unlink(missing_ok=True)  # its raw log (depth frames), if kept
        print(f"deleted {p}")
    return 0


def _recover(args: argparse.Namespace) -> int:
    from .align import AlignConfig
    from .episode import close_log

    logs = sorted(args.dataset.glob("episode_*.tplog"))
    if not logs:
        print(f"{args.dataset}: no partial episodes")
        return 0
    failed = 0
    for lp in logs:
        out = lp.with_suffix(".hdf5")
        if out.exists():
            print(f"{lp.name}: {out.name} already exists (a close that finished); leaving the log alone")
            continue
        try:
            meta = _meta(lp)
            cfg = AlignConfig(**meta.get("align", {"rate_hz": float(meta.get("rate_hz", 50.0))}))
            cams = tuple(meta.get("cameras", CAMERA_NAMES))
            res = close_log(lp, cfg, cams, keep_raw=args.keep_raw, depth=str(meta.get("depth", "raw_log")))
        except (ValueError, OSError) as exc:
            failed += 1
            print(f"{lp.name}: cannot recover: {exc}")
            continue
        s = res.summary
        print(
            f"{lp.name} -> {res.path.name}: {s['tuples']} tuples, {s['duration_s']:.1f} s, status "
            f"{read_attrs(res.path)['status']}"
        )
    return 1 if failed else 0


def _meta(path: Path) -> dict[str, Any]:
    """The ``#meta`` record a raw log starts with ({} if it was killed before writing it)."""
    from .rawlog import read_log

    for rec in read_log(path):
        if rec.key == "#meta":
            meta: dict[str, Any] = json.loads(rec.payload)
            return meta
        break
    return {}


def _export(args: argparse.Namespace) -> int:
    from .lerobot import export

    eps = []
    for _, p in list_episodes(args.dataset):
        if p.suffix != ".hdf5":
            print(f"skipping {p.name}: partial raw log (recover it first)")
            continue
        status = read_attrs(p).get("status")
        if status != "complete" and not args.include_partial:
            print(f"skipping {p.name}: status {status} (--include-partial exports it)")
            continue
        eps.append(p)
    res = export(eps, args.out, overwrite=args.overwrite, progress=sys.stderr.isatty())
    print(
        f"{res.out}: {res.episodes} episodes, {res.frames} frames in {res.seconds:.1f} s "
        f"({res.fps:.0f} frames/s, video codec {res.codec})"
    )
    return 0


ACTIONS: dict[str, Callable[[argparse.Namespace], int]] = {
    "list": _list,
    "show": _show,
    "validate": _validate,
    "delete": _delete,
    "recover": _recover,
    "export-lerobot": _export,
}


def run(args: argparse.Namespace) -> int:
    return ACTIONS[args.action](args)
