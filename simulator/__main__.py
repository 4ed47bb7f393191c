"""Command line: ``python -m simulator render NAME|scene.yaml [--out DIR] [--seed N] [--id ID]``
and ``python -m simulator ensure NAME [--seed N]`` (prints the cached session's path)."""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from .cache import ensure_session
from .config import load_scene
from .session import render_session


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m simulator", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render a scene into a session folder")
    r.add_argument("scene", help="scene name (sample_sessions/<name>/scene.yaml) or path to a scene.yaml")
    r.add_argument("--out", type=Path, default=None, help="output folder (default: ./sessions/<id>)")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--id", dest="session_id", default=None)
    e = sub.add_parser("ensure", help="render into the cache if needed; print the path")
    e.add_argument("scene")
    e.add_argument("--seed", type=int, default=None)
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    t0 = time.perf_counter()
    if args.cmd == "render":
        sc = load_scene(args.scene)
        sid = args.session_id or (sc.id if args.seed in (None, sc.seed) else f"{sc.id}-s{args.seed}")
        out = args.out or Path("sessions") / sid
        path = render_session(args.scene, out, seed=args.seed, session_id=args.session_id)
    else:
        path = ensure_session(args.scene, seed=args.seed)
    logging.getLogger("simulator").info("done in %.1f s", time.perf_counter() - t0)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
