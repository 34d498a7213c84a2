"""Print every Zenoh key expression TriPilot-FF uses: key, message type, publisher, rate.

Keys are shown with a <robot_id> placeholder, or filled in with --robot-id.
"""

from __future__ import annotations

import argparse
import json

from tripilot.shared import keys
from tripilot.shared.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable JSON list instead of a Markdown table")
    p.add_argument("--robot-id", metavar="ID", help="fill in this robot id instead of <robot_id>")


def run(args: argparse.Namespace) -> int:
    rows = keys.table_rows()
    if args.robot_id:
        try:
            keys.check_robot_id(args.robot_id)
        except ValueError as exc:
            raise ConfigError(f"--robot-id: {exc}") from None
        for row in rows:
            row["key"] = row["key"].replace("<robot_id>", args.robot_id)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(keys.table_markdown() if not args.robot_id else "\n".join(r["key"] for r in rows))
    return 0
