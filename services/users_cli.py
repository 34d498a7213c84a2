"""Manage the dashboard's users: names, roles and scrypt password hashes in one file (mode 0600).

    tripilot users add alice --file /etc/tripilot/ui-users.json             # asks for the password twice
    tripilot users add bob --role viewer --file ui-users.json --password-stdin < pw.txt
    tripilot users list --file ui-users.json
    tripilot users remove bob --file ui-users.json

Point the dashboard at the file with ``ui.auth.users_file``. An ``operator`` may
use every control; a ``viewer`` may watch when ``ui.auth.view_without_login`` is
false. E-stop needs no login. Passwords are never stored, only their scrypt hash.
"""

from __future__ import annotations

import argparse
import getpass
import sys

from tripilot.shared.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("add", "remove", "list"), help="what to do")
    p.add_argument("name", nargs="?", help="user name (add, remove)")
    p.add_argument("--file", required=True, metavar="FILE", help="the users file (ui.auth.users_file)")
    p.add_argument("--role", choices=("operator", "viewer"), default="operator", help="role of a new user")
    p.add_argument("--password-stdin", action="store_true", help="read the password from stdin (no prompt)")


def run(args: argparse.Namespace) -> int:
    from tripilot.services.ui.auth import UserStore

    store = UserStore(args.file)
    if args.action == "list":
        for name, user in sorted(store.load().items()):
            print(f"{name}\t{user.get('role', '?')}")
        return 0
    if not args.name:
        raise ConfigError(f"users {args.action}: name the user")
    if args.action == "remove":
        if not store.remove(args.name):
            raise ConfigError(f"no user {args.name!r} in {args.file}")
        print(f"removed {args.name} (sessions already open stay until they expire or the dashboard restarts)")
        return 0
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            raise ConfigError("the passwords differ")
    store.add(args.name, password, args.role)
    print(f"{args.name} ({args.role}) saved in {args.file}")
    return 0
