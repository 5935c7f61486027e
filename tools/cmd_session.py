"""``mbrig session``: inspect and verify capture session folders."""

from __future__ import annotations

import argparse
import json

from mbrig.errors import UsageError
from mbrig.formats.session import SessionFolder
from mbrig.tools import args as args_mod

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

DESCRIPTION = (
    "A session folder holds session.json, journal.jsonl (the only record of what is complete), "
    "scenes/NNNN/pos{k}.png with meta.json, and the calibration captures under calib/. "
    "`check` verifies every journaled file: present, decodable, of the recorded size and SHA-256; "
    "it lists missing or corrupt views, unfinished captures and what was moved aside and why: a "
    "redo (the lab mode's r: intended, captured again) or an interruption (Ctrl-C, a stage or camera "
    "error, a crash or power loss), and says what to do. Exit status: 0 OK (every journaled capture "
    "intact, nothing left unfinished; redos and interruptions that were captured again on resume are "
    "fine), 3 INTERRUPTED (intact, but an interruption left a capture not taken again, or fewer scenes "
    "than the plan's --count: --resume finishes it), 1 NOT OK (a journaled file is missing or corrupt)."
)
EPILOG = """\
examples:
  mbrig session check lab-2026-12-13          # verify every view against the journal
  mbrig session check lab-2026-12-13 --fast   # hashes only, no decoding
  mbrig session info lab-2026-12-13           # plan, rig, counts
"""


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="session_cmd", metavar="ACTION")
    p = sub.add_parser("check", help="verify a session against its journal",
                       description="Verify every journaled file of SESSION (presence, decoding, size, SHA-256).",
                       epilog="example:\n  mbrig session check lab-2026-12-13\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="the session folder")
    p.add_argument("--fast", action="store_true", help="check presence and hashes only, do not decode images")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args_mod.add_progress(p)
    p = sub.add_parser("info", help="summarise a session (plan, rig, counts)",
                       description="Print the plan, rig, camera and the completed capture counts of SESSION.",
                       epilog="example:\n  mbrig session info lab-2026-12-13\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", help="the session folder")


def run(args: argparse.Namespace) -> int:
    action = getattr(args, "session_cmd", None)
    if action is None:
        raise UsageError("name an action: mbrig session check SESSION | mbrig session info SESSION")
    folder = SessionFolder(args.session)
    if action == "check":
        with args_mod.progress_bar(args, unit="file", desc="check", dynamic_ncols=True) as bar:
            def tick(checked: int, total: int) -> None:
                bar.total = total
                bar.update(1)

            report = folder.check(decode=not args.fast, progress=tick)
        if args.json:
            print(json.dumps(report.to_json(), indent=2))
        else:
            print("\n".join(report.lines()))
        return report.exit_code
    info = folder.session_info
    rig = info.get("rig", {})
    cam = info.get("camera", {}).get("readback", {})
    print(f"session     {folder.path}  (started {info.get('started', '?')}, mbrig {info.get('software', {}).get('mbrig', '?')})")
    print(f"rig         {rig.get('kind', '?')}" + (f"  preset {rig.get('preset')} seed {rig.get('seed')}" if rig.get("kind") == "sim" else ""))
    planned = folder.plan_positions(info)
    if planned is not None:
        print(f"plan        positions {', '.join(f'{p:g}' for p in planned)} mm")
    if cam:
        print(f"camera      {cam.get('width')}x{cam.get('height')} {cam.get('fourcc', '')}")
    for kind in ("scene", "intrinsics", "stage"):
        print(f"{kind:<12}{len(folder.completed(kind))} completed")
    return 0
