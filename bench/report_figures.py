"""The report's figures one by one: construction, drawing and encoding CPU, in several trees.

``python bench/report_figures.py SESSION --tree before=DIR --tree after=DIR [--repeat 5] [--profile]``

SESSION must have had a full run. First the arguments of every figure function of
``pipeline.qa.report.plots`` are captured from one ``render_report`` of SESSION (this tree, one
thread, nothing written but the stage's page; pickled to a temporary folder). Then, for each
tree, a fresh process (the tree's ``.venv/bin/python``, the tree first on ``sys.path``) draws
every figure once (warm-up) and ``--repeat`` times more, and prints the least of each figure's
CPU (``time.process_time``), split into

* ``draw``: matplotlib's drawing (``FigureCanvasAgg.draw``, every canvas the function draws,
  or ``FigureCanvasSVG.print_svg``),
* ``encode``: ``cv2.imencode`` and the data URI's base64,
* ``build``: the rest (the figure's artists, the rasters' colour mapping and resizing).

``--profile``: also one cProfile pass over all figures per tree, with the share of a few parts
(tick creation, axis drawing, text, images, colour bars, legends, axes creation, encoding).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

NAMES = ["dem_maps", "lazma_figure", "vector_field", "working_area", "normalized_histogram", "pose_residuals",
         "offset_figure"]

CAPTURE = textwrap.dedent(r"""
    import os, pickle, sys
    os.environ["LUNAPIPE_WORKERS"] = "1"
    tree, session, out = sys.argv[1:4]
    sys.path.insert(0, tree)
    import pipeline.qa.report as R
    import pipeline.qa.report.plots as P
    R.builders()
    for name in NAMES_JSON:
        f = getattr(P, name)
        def g(*a, __f=f, __n=name, **k):
            with open(os.path.join(out, __n + ".pkl"), "wb") as fh:
                pickle.dump((a, k), fh)
            return __f(*a, **k)
        setattr(P, name, g)
    from pipeline.cli import main
    main(["run", session, "--only", "render_report", "--force"])
""").replace("NAMES_JSON", json.dumps(NAMES))

DRAW = textwrap.dedent(r"""
    import cProfile, json, os, pickle, pstats, sys, time
    tree, cap, repeat, profile = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
    sys.path.insert(0, tree)
    import cv2
    import pipeline.qa.report.plots as P
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.backends.backend_svg import FigureCanvasSVG
    acc = {"draw": 0.0, "encode": 0.0}

    def timed(fn, key):
        def g(*a, **k):
            t = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += time.process_time() - t
        return g

    FigureCanvasAgg.draw = timed(FigureCanvasAgg.draw, "draw")
    FigureCanvasSVG.print_svg = timed(FigureCanvasSVG.print_svg, "draw")
    cv2.imencode = timed(cv2.imencode, "encode")
    P.data_uri = timed(P.data_uri, "encode")
    names = [n for n in NAMES_JSON if os.path.exists(os.path.join(cap, n + ".pkl"))]
    args = {}
    for n in names:
        with open(os.path.join(cap, n + ".pkl"), "rb") as fh:
            args[n] = pickle.load(fh)
    for n in names:
        getattr(P, n)(*args[n][0], **args[n][1])
    out = {}
    for n in names:
        best = None
        for _ in range(repeat):
            acc["draw"] = acc["encode"] = 0.0
            t = time.process_time()
            getattr(P, n)(*args[n][0], **args[n][1])
            total = time.process_time() - t
            r = {"build": total - acc["draw"] - acc["encode"], "draw": acc["draw"], "encode": acc["encode"]}
            if best is None or sum(r.values()) < sum(best.values()):
                best = r
        out[n] = {k: round(v, 3) for k, v in best.items()}
    shares = {}
    if profile:
        pr = cProfile.Profile()
        pr.enable()
        for n in names:
            getattr(P, n)(*args[n][0], **args[n][1])
        pr.disable()
        st = pstats.Stats(pr)
        whole = sum(v[2] for v in st.stats.values())

        def cum(path, func, min_line=0):
            return sum(v[3] for (f, l, fn), v in st.stats.items() if f.endswith(path) and fn == func and l >= min_line)

        parts = {"tick creation (Axis._get_tick)": cum("matplotlib/axis.py", "_get_tick"),
                 "axis drawing (Axis.draw: ticks, tick labels, axis label)": cum("matplotlib/axis.py", "draw", 1400),
                 "text drawing (Text.draw, all text)": cum("matplotlib/text.py", "draw"),
                 "axes creation (add_subplot, add_axes)": cum("matplotlib/figure.py", "add_subplot")
                 + cum("matplotlib/figure.py", "add_axes"),
                 "legends (Legend.draw)": cum("matplotlib/legend.py", "draw"),
                 "colour bars built (Figure.colorbar)": cum("matplotlib/figure.py", "colorbar"),
                 "images resampled (make_image)": cum("matplotlib/image.py", "make_image"),
                 "contour + clabel built": cum("matplotlib/axes/_axes.py", "contour")
                 + cum("matplotlib/contour.py", "clabel")}
        shares = {k: round(100 * v / whole, 1) for k, v in parts.items()}
    print(json.dumps({"figures": out, "profile_share_pct": shares}))
""").replace("NAMES_JSON", json.dumps(NAMES))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("session")
    ap.add_argument("--tree", action="append", required=True, help="name=DIR")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args()
    trees = dict(t.split("=", 1) for t in a.tree)
    here = Path(__file__).resolve().parents[1]
    res: dict = {}
    with tempfile.TemporaryDirectory() as cap:
        subprocess.run([sys.executable, "-c", CAPTURE, str(here), str(Path(a.session).resolve()), cap], check=True,
                       cwd=str(here), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for name, tree in trees.items():
            t = Path(tree).resolve()
            r = subprocess.run([str(t / ".venv" / "bin" / "python"), "-c", DRAW, str(t), cap, str(a.repeat),
                                "1" if a.profile else "0"], check=True, cwd=str(t), capture_output=True, text=True,
                               env={**os.environ, "LUNAPIPE_WORKERS": "1"})
            res[name] = json.loads(r.stdout.strip().splitlines()[-1])
    for r in res.values():
        tot = {k: round(sum(f[k] for f in r["figures"].values()), 3) for k in ("build", "draw", "encode")}
        r["total"] = {**tot, "all": round(sum(tot.values()), 3)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
