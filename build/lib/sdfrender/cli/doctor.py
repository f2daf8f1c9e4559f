"""``sdfrender doctor``: checks versions, Dr.Jit's LLVM backend and a smoke render; exit 1 names the first problem."""

from __future__ import annotations

import argparse
import sys

from sdfrender.cli.common import EXIT_FAILURES, EXIT_OK


def add_parser(commands) -> None:
    doctor = commands.add_parser("doctor", help="check versions, Dr.Jit's LLVM backend and a smoke render")
    doctor.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sdfrender.render.doctor import run_checks

    checks = run_checks()
    for check in checks:
        print(f"{'ok' if check.ok else 'FAIL':>4}  {check.name:<13} {check.detail}")
    failed = [check for check in checks if not check.ok]
    if failed:
        print(f"sdfrender doctor: {len(failed)} problem(s): {failed[0].detail}", file=sys.stderr)
        return EXIT_FAILURES
    print("everything needed is in place")
    return EXIT_OK
