"""Issue 20's "never confidently wrong" goals on good sessions: every check's result, and each
target command's miss against its own stated 3σ.

``python bench/trust_runs.py [--json FILE] [NAME ...]``

For each session (default: the small bench sessions and robustness variants, ``SESSIONS``) a
fresh copy (``.cache/bench_runs/trust-NAME``, as ``bench/robustness.py``) goes through
``python -m pipeline run`` and ``python -m pipeline evaluate``. Per session it records

* the run's exit code and last error line (a refusal of a good session is a false refusal);
* every consistency check of every artifact (``checks`` fields of the JSON files in ``out/``):
  name, result, measured, threshold;
* per target with a command: the command's miss against the simulator's truth
  (``evaluation.json`` ``targets.per_target.*.command_miss_mm``) over the target's stated
  ``placement_radius_3sigma_mm`` (``targets.json``), and the LAZMA final command's (``LAZMA``:
  ``evaluation.json`` ``lazma.miss_mm`` over ``lazma.json`` ``radius_3sigma_mm``): the goal is no
  exit-0 run with a ratio above 1.

Prints the per-session summary (JSON) and writes everything to ``--json``; ``--tables JSON ...``
prints the markdown tables of BENCHMARKS.md from result files.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

SCENES = ROOT / "bench" / "scenes"
SESSIONS: dict[str, tuple[str, int | None, float | None]] = {
    "bench_small": ("bench_small", None, None),
    "bench_small-s2": ("bench_small", 2, None),
    "blur": ("bench_small", None, 0.9),
    **{n: (str(SCENES / f"{n}.yaml"), None, None)
       for n in ("dim16", "wide_lowsun", "dict5x5", "gzu_checker_small", "gzu_stripes_small", "gzu_stem_small",
                 "gzu_sectors_small", "lowtex_small", "lowtex10_small", "lowtex10_512")},
}
"""Name → (scene, seed, extra blur σ px)."""
TESTS_SCENES = ROOT / "tests" / "scenes"
UNSEEN: dict[str, tuple[str, int | None, float | None]] = {
    "noise": ("bench_small", None, None),
    "occluded": ("bench_small", None, None),
    "jpeg": ("bench_small", None, None),
    "right_dim": ("bench_small", None, None),
    "reference_dim": ("bench_small", None, None),
    "bits12": ("bench_small", None, None),
    "tele768": (str(TESTS_SCENES / "lazma_tele_768.yaml"), None, None),
    "fisheye768": (str(TESTS_SCENES / "lazma_fisheye_768.yaml"), None, None),
}
"""Variants unlike the developed-on sessions, not in the default set (name them): ``noise``
(bench_small with Gaussian noise of σ = 6 DN added to every image, :func:`add_noise`),
``occluded`` (bench_small with a dark blob on the right survey camera's lens,
:func:`occlude`), ``jpeg`` (every image through JPEG at quality 60 and back: block artefacts),
``right_dim`` (every right-camera image at 0.55 gain and gamma 1.3: cameras unlike each other,
:func:`regrade`), ``reference_dim`` (the LAZMA reference image, taken on the ground bench, at
0.7 gain and gamma 1.2), ``bits12`` (every image a 16-bit PNG holding 12 bits, as a 12-bit
camera writes them: :func:`to_12_bit`), and the 768² tele and fisheye sessions of the LAZMA σ tests run whole."""
BIG = {"bench": ("bench", None, None), "hard": ("hard", None, None)}


def session_images(root: Path, pattern: str = "*.png", dtype: type | None = None):
    """``(path, image)`` of every image of a session folder matching ``pattern`` outside ``truth/``
    (read unchanged; only those of ``dtype`` when given), in path order."""
    import cv2
    for f in sorted(root.rglob(pattern)):
        if "truth" in f.relative_to(root).parts:
            continue
        im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if dtype is None or im.dtype == dtype:
            yield f, im


def add_noise(root: Path, sigma_dn: float, seed: int = 7) -> None:
    """Add Gaussian noise of ``sigma_dn`` (8-bit DN; scaled to the bit depth) to every image
    of a session folder in place (``truth/`` left alone)."""
    import cv2
    rng = np.random.default_rng(seed)
    for f, im in session_images(root):
        top = np.iinfo(im.dtype).max
        out = im.astype(np.float64) + rng.normal(0.0, sigma_dn * (top / 255.0), im.shape)
        cv2.imwrite(str(f), np.clip(np.rint(out), 0, top).astype(im.dtype))


def occlude(root: Path, rel: str = "survey/right.png", centre_frac: tuple[float, float] = (0.62, 0.58),
            radius_frac: float = 0.07) -> None:
    """Paint a soft dark blob (dust or a shadowing part on the lens: 10 % of the local level at its
    centre, a Gaussian edge) onto one image of a session in place."""
    import cv2
    f = root / rel
    im = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    h, w = im.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.hypot(xx - centre_frac[0] * w, yy - centre_frac[1] * h) / (radius_frac * w)
    gain = 1.0 - 0.9 * np.exp(-0.5 * np.maximum(d, 0.0) ** 4)
    if im.ndim == 3:
        gain = gain[..., None]
    cv2.imwrite(str(f), np.clip(np.rint(im * gain), 0, np.iinfo(im.dtype).max).astype(im.dtype))


def jpeg_round_trip(root: Path, quality: int = 60) -> None:
    """Every 8-bit image of a session folder through JPEG at ``quality`` and back, in place."""
    import cv2
    for f, im in session_images(root, dtype=np.uint8):
        ok, buf = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        cv2.imwrite(str(f), cv2.imdecode(buf, cv2.IMREAD_UNCHANGED))


def regrade(root: Path, name: str = "right.png", gain: float = 0.55, gamma: float = 1.3) -> None:
    """Every image called ``name`` of a session folder regraded in place: ``top·gain·(v/top)^gamma``."""
    import cv2
    for f, im in session_images(root, name):
        top = float(np.iinfo(im.dtype).max)
        out = top * gain * np.power(im / top, gamma)
        cv2.imwrite(str(f), np.clip(np.rint(out), 0, top).astype(im.dtype))


def to_12_bit(root: Path) -> None:
    """Every 8-bit image of a session folder as a 16-bit PNG holding 12 bits (0 … 4095, as a
    12-bit camera writes them), in place, with the rounding noise of 12 bits."""
    import cv2
    rng = np.random.default_rng(12)
    for f, im in session_images(root, dtype=np.uint8):
        v = im.astype(np.float64) * (4095.0 / 255.0) + rng.uniform(-0.5, 0.5, im.shape)
        cv2.imwrite(str(f), np.clip(np.rint(v), 0, 4095).astype(np.uint16))


def prepare(name: str) -> Path:
    from robustness import blur_images
    from sessions import prepare as copy_session
    scene, seed, blur = {**SESSIONS, **UNSEEN, **BIG}[name]
    dst = copy_session(scene, seed, f"trust-{name}")
    if blur:
        blur_images(dst, blur)
    if name == "noise":
        add_noise(dst, 6.0)
    if name == "occluded":
        occlude(dst)
    if name == "jpeg":
        jpeg_round_trip(dst)
    if name == "right_dim":
        regrade(dst)
    if name == "bits12":
        to_12_bit(dst)
    if name == "reference_dim":
        regrade(dst, "reference_left.png", 0.7, 1.2)
    return dst


def artifact_checks(out: Path) -> list[dict[str, Any]]:
    """Every CheckRec of every JSON artifact under out/ (with the artifact's path)."""
    found = []
    for p in sorted(out.rglob("*.json")):
        rel = p.relative_to(out).as_posix()
        if rel.startswith((".staging", "metrics/")) or rel in ("evaluation.json", "run.json", "metrics.json"):
            continue
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and isinstance(data.get("checks"), list):
            for c in data["checks"]:
                found.append({"artifact": rel, "name": c.get("name"), "result": c.get("result"),
                              "measured": c.get("measured"), "threshold": c.get("threshold"), "unit": c.get("unit"),
                              "sense": c.get("sense")})
    return found


def target_ratios(out: Path) -> list[dict[str, Any]]:
    """Per target with a command: command miss (truth) / stated placement 3σ radius."""
    ev = json.loads((out / "evaluation.json").read_text())
    per = (ev.get("targets") or {}).get("per_target", {})
    tg = json.loads((out / "targets.json").read_text()).get("targets", {})
    rows = []
    for tid, r in per.items():
        miss = r.get("command_miss_mm")
        rad = (tg.get(tid) or {}).get("placement_radius_3sigma_mm")
        if miss is None or rad is None:
            continue
        rows.append({"id": tid, "source": r.get("source"), "miss_mm": miss, "radius_3sigma_mm": rad,
                     "ratio": miss / rad if rad else None, "err_mm": r.get("err_mm")})
    lz_miss = (ev.get("lazma") or {}).get("miss_mm")
    if lz_miss is not None and (out / "lazma.json").is_file():
        rad = json.loads((out / "lazma.json").read_text()).get("radius_3sigma_mm")
        if rad:
            rows.append({"id": "LAZMA", "source": "lazma", "miss_mm": lz_miss, "radius_3sigma_mm": rad,
                         "ratio": lz_miss / rad, "err_mm": None})
    return rows


def run_one(name: str) -> dict[str, Any]:
    session = prepare(name)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(session)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    res: dict[str, Any] = {"name": name, "exit": r.returncode, "run_s": round(time.perf_counter() - t0, 1),
                           "warnings": [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]}
    if r.returncode != 0:
        res["error"] = (r.stderr.strip().splitlines() or [""])[-1]
    out = session / "out"
    res["checks"] = artifact_checks(out)
    e = subprocess.run([sys.executable, "-m", "pipeline", "evaluate", str(session)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    if e.returncode == 0 and r.returncode == 0:
        _score(out, res)
        res["picks"] = pick_rows(session)
    else:
        res["evaluate_error"] = (e.stderr.strip().splitlines() or [""])[-1]
    return res


def retarget_one(name: str, res: dict[str, Any]) -> dict[str, Any]:
    """Rerun ``compute_targets`` alone (``--only compute_targets --force``) on the session's copy
    left by :func:`run_one` (``.cache/bench_runs/trust-NAME``, its other outputs kept) and score it
    again: the commands' miss / stated 3σ and the refined picks against truth after a change of
    the targets' code only."""
    from sessions import WORK
    session = WORK / f"trust-{name}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(session), "--only", "compute_targets", "--force"],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    res = dict(res, retarget_exit=r.returncode)
    e = subprocess.run([sys.executable, "-m", "pipeline", "evaluate", str(session)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    if r.returncode == 0 and e.returncode == 0:
        _score(session / "out", res)
        res["picks"] = pick_rows(session)
    return res


def _score(out: Path, res: dict[str, Any]) -> None:
    per = json.loads((out / "evaluation.json").read_text()).get("targets", {}).get("per_target", {})
    res["normalized_picks"] = {t: r["normalized"] for t, r in per.items()
                               if r.get("source") == "picks" and r.get("normalized") is not None}
    res["targets"] = target_ratios(out)
    ratios = [t["ratio"] for t in res["targets"] if t["ratio"] is not None]
    res["max_ratio"] = max(ratios) if ratios else None
    res["n_over_1"] = sum(1 for x in ratios if x > 1.0)


def pick_rows(session: Path) -> list[dict[str, Any]]:
    """The refined picks against truth (``bench/trust_picks.py``); [] when it cannot run."""
    from trust_picks import analyse
    try:
        return analyse(session)
    except (OSError, KeyError, ValueError) as exc:
        return [{"error": str(exc)}]


def summary(res: dict[str, Any]) -> dict[str, Any]:
    counts: dict[str, int] = {}
    for c in res["checks"]:
        counts[c["result"]] = counts.get(c["result"], 0) + 1
    worst = max(res.get("targets", []), key=lambda t: t["ratio"] or 0, default=None)
    return {"exit": res["exit"], "error": res.get("error"), "checks": counts,
            "not_pass": [f"{c['name']}={c['result']}" for c in res["checks"] if c["result"] not in ("pass", "skipped")],
            "targets": len(res.get("targets", [])), "max_ratio": res.get("max_ratio"), "n_over_1": res.get("n_over_1"),
            "worst": worst, "run_s": res["run_s"]}


def tables(done: dict[str, Any]) -> str:
    """Markdown: per session the exit code, check counts and the worst command miss / stated 3σ;
    per check the sessions where it did not pass (a fail on a good session is a false refusal)."""
    rows = ["| session | exit | checks pass / warn / fail / skipped | not passing | targets with a command | "
            "max miss / 3σ (target: miss, 3σ radius mm) | LAZMA final command: miss / 3σ (mm) |",
            "|---|---|---|---|---|---|---|"]
    per_check: dict[str, dict[str, list[str]]] = {}
    margins: dict[str, tuple[float, float, float, str]] = {}
    for name, res in done.items():
        sm = summary(res)
        c = sm["checks"]
        w = sm["worst"]
        worst = (f"{sm['max_ratio']:.2f} ({w['id']}: {w['miss_mm']:.2f}, {w['radius_3sigma_mm']:.2f})"
                 if w and sm["max_ratio"] is not None else "–")
        lz = next((t for t in res.get("targets", []) if t["id"] == "LAZMA"), None)
        lz_s = f"{lz['ratio']:.2f} ({lz['miss_mm']:.3f}, {lz['radius_3sigma_mm']:.3f})" if lz else "–"
        rows.append(f"| {name} | {sm['exit']} | {c.get('pass', 0)} / {c.get('warn', 0)} / {c.get('fail', 0)} / "
                    f"{c.get('skipped', 0)} | {', '.join(sm['not_pass']) or '–'} | {sm['targets']} | {worst} | "
                    f"{lz_s} |")
        for ch in res["checks"]:
            g = _group(ch["name"])
            per_check.setdefault(g, {}).setdefault(ch["result"], []).append(name)
            k = _closeness(ch)
            if k is not None and (g not in margins or k > margins[g][0]):
                margins[g] = (k, ch["measured"], ch["threshold"], name)
    z = [v for res in done.values() for v in (res.get("normalized_picks") or {}).values()]
    ratios = [t["ratio"] for res in done.values() for t in res.get("targets", []) if t.get("ratio") is not None]
    if z:
        rows += ["", f"Pick targets' normalized error (evaluation.json, per degree of freedom): {len(z)} picks, "
                 f"RMS {float(np.sqrt(np.mean(np.square(z)))):.2f}, max {max(z):.2f}. Commands: {len(ratios)}, "
                 f"{sum(1 for x in ratios if x > 1)} beyond their stated 3σ, ratio max {max(ratios):.2f}, "
                 f"mean {float(np.mean(ratios)):.2f}."]
    rows += ["", "| check (per position / pose: all of them) | records | sessions | pass | warn | "
             "fail (false refusal) | skipped | closest to its threshold: measured / threshold (session) |",
             "|---|---|---|---|---|---|---|---|"]
    for cname in sorted(per_check):
        r = per_check[cname]
        n = sum(len(v) for v in r.values())
        sess = {x for v in r.values() for x in v}
        m = margins.get(cname)
        close = f"{m[1]:.3g} / {m[2]:.3g} ({m[3]})" if m else "–"
        warn, fail = (", ".join(sorted(set(r.get(k, [])))) or "0" for k in ("warn", "fail"))
        rows.append(f"| {cname} | {n} | {len(sess)} | {len(r.get('pass', []))} | {warn} | {fail} | "
                    f"{len(r.get('skipped', []))} | {close} |")
    rows += ["", "| session | " + " | ".join(f"{n}: result, measured / threshold (ratio)" for n in PER_SESSION) + " |",
             "|---|" + "---|" * len(PER_SESSION)]
    for name, res in done.items():
        cells = []
        for n in PER_SESSION:
            ch = next((c for c in res["checks"] if c["name"] == n), None)
            k = _closeness(ch) if ch else None
            cells.append("–" if ch is None else f"{ch['result']}" + (
                f", {ch['measured']:.3g} / {ch['threshold']:.3g} ({k:.2f})" if k is not None else ""))
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


PER_SESSION = ("align_lazma.control_position", "align_lazma.control_marks")
"""Checks whose record :func:`tables` prints for every session (their margin)."""


def _group(name: str) -> str:
    """orient.image_fit.to_left.left → orient.image_fit (the per-position and per-pose records together)."""
    return ".".join(name.split(".")[:2])


def _closeness(c: dict[str, Any]) -> float | None:
    """How near a record is to its threshold: measured / threshold (at_most), threshold / measured (at_least)."""
    m, t = c.get("measured"), c.get("threshold")
    if m is None or t is None:
        return None
    if c.get("sense") == "at_least":
        return t / m if m > 0 else float("inf")
    return m / t if t > 0 else (0.0 if m <= 0 else float("inf"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--json", type=Path, default=ROOT / ".cache" / "trust_runs.json")
    ap.add_argument("--retarget", action="store_true",
                    help="rerun compute_targets alone on the copies of an earlier run (--json) and score again")
    ap.add_argument("--rescore", action="store_true",
                    help="score the copies of an earlier run (--json) again from their out/, running nothing")
    ap.add_argument("--tables", nargs="+", type=Path, metavar="JSON",
                    help="print the markdown tables of these result files (merged) and exit")
    a = ap.parse_args(argv)
    if a.tables:
        merged: dict[str, Any] = {}
        for p in a.tables:
            merged.update(json.loads(p.read_text()))
        print(tables(merged))
        return 0
    done: dict[str, Any] = json.loads(a.json.read_text()) if a.json.exists() else {}
    names = a.names or (list(done) if a.retarget or a.rescore else list(SESSIONS))
    for n in names:
        if a.rescore:
            from sessions import WORK
            _score(WORK / f"trust-{n}" / "out", done[n])
            done[n]["picks"] = pick_rows(WORK / f"trust-{n}")
        else:
            done[n] = retarget_one(n, done[n]) if a.retarget else run_one(n)
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(done, indent=1))
        print(json.dumps({n: summary(done[n])}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
