"""``align_lazma.control_position``'s reach (issue 20): the arm marks hidden in both LAZMA images and
``lazma.control_command`` moved by small amounts (the control image taken at another command than the
manifest says), which moves are refused and which pass, and how far the final command then misses.

``python bench/control_moves.py [--json FILE] NAME ...``

NAME is a session copy left by ``bench/trust_runs.py`` (``.cache/bench_runs/trust-NAME``, with the
``out/`` of its whole run: orientation and registration from the pipeline itself). For each move
(``MOVES``: Δaz °, Δr mm, Δh mm; the first, no move) a fresh copy (``.cache/bench_runs/moves-NAME``)
gets the marks painted over (``bad_input_mislabeled.hide_arm_marks``) and the moved command, and goes
through ``python -m pipeline run --only align_lazma --force``. Per move it records the exit code and
the last error line, ``control_position``'s record (measured / threshold, from ``lazma.json``; from
the error line on a refusal), the stated LAZMA σ and the final command's horizontal miss of the
window (simulator truth) against 3σ. ``--marks`` adds the same moves with the marks left in view;
``--moves`` makes other moves (``--moves 0,0,0``: the correct command alone, no false refusal).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bad_input_mislabeled import hide_arm_marks  # noqa: E402
from sessions import WORK  # noqa: E402

MOVES: list[tuple[float, float, float]] = [
    (0.0, 0.0, 0.0),
    (0.25, 0.0, 0.0), (-0.25, 0.0, 0.0), (0.5, 0.0, 0.0), (-0.5, 0.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0),
    (0.0, 2.0, 0.0), (0.0, -2.0, 0.0), (0.0, 4.0, 0.0), (0.0, -4.0, 0.0),
    (0.0, 0.0, 3.0), (0.0, 0.0, -3.0),
]
"""(Δaz °, Δr mm, Δh mm) added to ``lazma.control_command``."""
LAZMA = ("lazma/reference_left.png", "lazma/control_left.png")
NAME = "align_lazma.control_position"


def realized_xy(cmd: dict[str, float], kin: dict[str, float]) -> np.ndarray:
    """Where the simulated arm puts the GZU centre (x, y mm OSKM) for a command (its radial error)."""
    r = cmd["r_mm"] * kin["r_scale"] + kin["dr_mm"]
    a = np.radians(cmd["az_deg"])
    return np.array([r * np.sin(a), r * np.cos(a)])


def move_distance_mm(base: dict[str, float], move: tuple[float, float, float], kin: dict[str, float]) -> float:
    """How far (mm, horizontal) the moved command's GZU is from the stated one's: the final command's
    miss the move causes when nothing notices it."""
    moved = {"az_deg": base["az_deg"] + move[0], "r_mm": base["r_mm"] + move[1]}
    return float(np.linalg.norm(realized_xy(moved, kin) - realized_xy(base, kin)))


def refusal(error: str) -> dict[str, Any]:
    """The refusing check of an error line (``(NAME: MEASURED UNIT, must be <= THRESHOLD UNIT``):
    ``refused_by``, ``measured``, ``threshold``, ``unit`` (only ``refused_by`` when no figure)."""
    g = re.search(r"\((align_lazma\.[a-z_]+): ([-0-9.e+]+) ([^,]*), must be [<>]= ([-0-9.e+]+)", error)
    if g:
        return {"refused_by": g[1], "measured": float(g[2]), "unit": g[3], "threshold": float(g[4])}
    return {"refused_by": (re.search(r"(align_lazma\.[a-z_]+)", error) or [None, None])[1]}


def run_move(src: Path, dst: Path, move: tuple[float, float, float], hide: bool) -> dict[str, Any]:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report*", ".staging"))
    (dst / "out" / "lazma.json").unlink(missing_ok=True)
    if hide:
        for rel in LAZMA:
            im = cv2.imread(str(dst / rel), cv2.IMREAD_UNCHANGED)
            assert cv2.imwrite(str(dst / rel), hide_arm_marks(im))
    m = yaml.safe_load((dst / "session.yaml").read_text())
    c = m["lazma"]["control_command"]
    base = {k: float(c[k]) for k in ("az_deg", "r_mm", "h_mm")}
    c["az_deg"], c["r_mm"], c["h_mm"] = base["az_deg"] + move[0], base["r_mm"] + move[1], base["h_mm"] + move[2]
    (dst / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
    truth = json.loads((dst / "truth" / "truth.json").read_text())
    kin = truth["kinematic_error"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(dst), "--only", "align_lazma", "--force"],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    res: dict[str, Any] = {"move": list(move), "hide": hide, "exit": r.returncode,
                           "move_mm": move_distance_mm(base, move, kin)}
    if r.returncode != 0:
        res["error"] = (r.stderr.strip().splitlines() or [""])[-1]
        res.update(refusal(res["error"]))
        return res
    lz = json.loads((dst / "out" / "lazma.json").read_text())
    cp = next((c for c in lz["checks"] if c["name"] == NAME), None)
    marks = next((c for c in lz["checks"] if c["name"] == "align_lazma.control_marks"), None)
    res.update(result=cp and cp["result"], measured=cp and cp["measured"], threshold=cp and cp["threshold"],
               evidence=cp and cp.get("evidence"), marks=marks and marks["result"], sigma_mm=lz["sigma_mm"],
               warnings=[ln for ln in r.stderr.splitlines() if ln.startswith("warning:")])
    miss = realized_xy(lz["final_command"], kin) - np.asarray(truth["lazma_window_center_oskm_mm"][:2], float)
    res["miss_mm"] = float(np.linalg.norm(miss))
    res["miss_over_3sigma"] = res["miss_mm"] / (3.0 * lz["sigma_mm"])
    return res


def table(done: dict[str, list[dict[str, Any]]]) -> str:
    rows = ["| session | marks | move (Δaz °, Δr mm, Δh mm) | GZU moved (mm) | exit | control_position: result, "
            "measured / threshold (mm) | final command miss (mm) / stated 3σ (mm) | refused by / warning |",
            "|---|---|---|---|---|---|---|---|"]
    for name, rs in done.items():
        for r in rs:
            mv = ", ".join(f"{v:+g}" for v in r["move"])
            meas = (f"{r['measured']:.2f} / {r['threshold']:.2f}" if r.get("measured") is not None
                    and r.get("threshold") is not None else "–")
            if r["exit"] == 0:
                res = f"{r['result']}, {meas}"
                miss = f"{r['miss_mm']:.2f} / {3 * r['sigma_mm']:.2f} ({r['miss_over_3sigma']:.1f}×)"
                note = "; ".join(w.split(":")[1].strip() for w in r.get("warnings", []) if NAME in w) or "–"
            else:
                f = refusal(r.get("error", ""))
                res = (f"fail, {f['measured']:.3g} / {f['threshold']:.3g} {f['unit']}" if "measured" in f else "–")
                miss = "–"
                note = f["refused_by"] or r.get("error", "")[:80]
            rows.append(f"| {name} | {'hidden' if r['hide'] else 'seen'} | {mv} | {r['move_mm']:.2f} | {r['exit']} | "
                        f"{res} | {miss} | {note} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--json", type=Path, default=ROOT / ".cache" / "control_moves.json")
    ap.add_argument("--marks", action="store_true", help="also the moves with the arm marks in view")
    ap.add_argument("--moves", help="the moves to make instead of MOVES: 'daz,dr,dh;daz,dr,dh;...'")
    ap.add_argument("--table", nargs="+", type=Path, metavar="JSON", help="print the markdown table and exit")
    a = ap.parse_args(argv)
    if a.table:
        merged: dict[str, Any] = {}
        for p in a.table:
            merged.update(json.loads(p.read_text()))
        print(table(merged))
        return 0
    moves = ([tuple(float(v) for v in m.split(",")) for m in a.moves.split(";")] if a.moves else MOVES)
    done: dict[str, Any] = json.loads(a.json.read_text()) if a.json.exists() else {}
    for n in a.names:
        src = WORK / f"trust-{n}"
        if not (src / "out" / "registration.json").is_file():
            print(f"error: {src}: no out/registration.json (run bench/trust_runs.py {n} first)", file=sys.stderr)
            return 2
        done[n] = []
        for hide in ([True, False] if a.marks else [True]):
            for mv in moves:
                r = run_move(src, WORK / f"moves-{n}", mv, hide)
                done[n].append(r)
                a.json.parent.mkdir(parents=True, exist_ok=True)
                a.json.write_text(json.dumps(done, indent=1))
                keys = ("move", "hide", "exit", "move_mm", "result", "measured", "threshold", "miss_mm",
                        "miss_over_3sigma", "refused_by")
                print(json.dumps({n: {k: r.get(k) for k in keys}}), flush=True)
        shutil.rmtree(WORK / f"moves-{n}", ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
