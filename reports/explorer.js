/* Target explorer (pipeline/qa/report/explorer.py): the OSKM point under the pointer, the arm
   command for it, reachability, height σ and the predicted 3σ placement radius.
   Same arithmetic as pipeline.photogrammetry.targets: dem_height (bilinear, cell [0,0] centre
   at (x0, y0), columns +X, rows +Y), command_for_point (az = atan2(x, y), r = (hypot(x, y) - dr) /
   r_scale, h = z) and reachability (limits inclusive). No network, no storage. */
(function () {
  "use strict";
  function f32(b64) {
    if (!b64) { return null; }
    var s = atob(b64), n = s.length, u = new Uint8Array(n);
    for (var i = 0; i < n; i++) { u[i] = s.charCodeAt(i); }
    return new Float32Array(u.buffer);
  }
  function bilinear(a, rows, cols, x0, y0, cell, x, y) {
    var fc = (x - x0) / cell, fr = (y - y0) / cell;
    if (!(fc >= 0 && fc <= cols - 1 && fr >= 0 && fr <= rows - 1)) { return {ok: false, why: "outside the DEM"}; }
    var c0 = Math.min(Math.floor(fc), cols - 2), r0 = Math.min(Math.floor(fr), rows - 2);
    var u = fc - c0, v = fr - r0;
    var q00 = a[r0 * cols + c0], q01 = a[r0 * cols + c0 + 1], q10 = a[(r0 + 1) * cols + c0],
        q11 = a[(r0 + 1) * cols + c0 + 1];
    if (!(isFinite(q00) && isFinite(q01) && isFinite(q10) && isFinite(q11))) { return {ok: false, why: "no height"}; }
    return {ok: true, v: q00 * (1 - u) * (1 - v) + q01 * u * (1 - v) + q10 * (1 - u) * v + q11 * u * v};
  }
  function spread(a, rows, cols, x0, y0, cell, x, y) {
    /* the terrain's spread about a plane fitted over the 4x4 cells around the point's nearest cell,
       mm (pipeline.photogrammetry.targets.dem_height) */
    var fc = (x - x0) / cell, fr = (y - y0) / cell;
    var c0 = Math.min(Math.floor(fc + 0.5), cols - 2), r0 = Math.min(Math.floor(fr + 0.5), rows - 2);
    var ra = Math.max(r0 - 1, 0), ca = Math.max(c0 - 1, 0), rb = Math.min(r0 + 3, rows), cb = Math.min(c0 + 3, cols);
    var S = [[0, 0, 0], [0, 0, 0], [0, 0, 0]], b = [0, 0, 0], pts = [];
    for (var r = ra; r < rb; r++) {
      for (var c = ca; c < cb; c++) {
        var z = a[r * cols + c];
        if (!isFinite(z)) { continue; }
        var v = [r - ra, c - ca, 1];
        pts.push([v, z]);
        for (var i = 0; i < 3; i++) { b[i] += v[i] * z; for (var j = 0; j < 3; j++) { S[i][j] += v[i] * v[j]; } }
      }
    }
    if (pts.length < 4) { return 0; }
    function det(M) {
      return M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1]) - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0]) +
             M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]);
    }
    var D0 = det(S), coef = [0, 0, 0];
    for (var k = 0; k < 3; k++) {
      var M = S.map(function (row, i) { return row.map(function (e, j) { return j === k ? b[i] : e; }); });
      coef[k] = det(M) / D0;
    }
    var ss = 0;
    for (var q = 0; q < pts.length; q++) {
      var v2 = pts[q][0], res = pts[q][1] - (coef[0] * v2[0] + coef[1] * v2[1] + coef[2]);
      ss += res * res;
    }
    return Math.sqrt(ss / Math.max(1, pts.length - 3));
  }
  function nearestFinite(a, rows, cols, x0, y0, step, x, y) {
    /* bilinear where the four nodes are known, else the nearest known node */
    var b = bilinear(a, rows, cols, x0, y0, step, x, y);
    if (b.ok) { return b.v; }
    var c = Math.round((x - x0) / step), r = Math.round((y - y0) / step), best = NaN, bd = 1e99;
    for (var dr = -1; dr <= 1; dr++) {
      for (var dc = -1; dc <= 1; dc++) {
        var rr = r + dr, cc = c + dc;
        if (rr < 0 || cc < 0 || rr >= rows || cc >= cols) { continue; }
        var val = a[rr * cols + cc], d = dr * dr + dc * dc;
        if (isFinite(val) && d < bd) { bd = d; best = val; }
      }
    }
    return best;
  }
  function g(v) { return String(Number(v.toPrecision(6))); }
  function reach(cmd, lim) {
    var out = [], names = [["az_deg", cmd.az, "deg"], ["r_mm", cmd.r, "mm"], ["h_mm", cmd.h, "mm"]];
    for (var i = 0; i < 3; i++) {
      var n = names[i], lo = lim[n[0]][0], hi = lim[n[0]][1];
      if (!(lo <= n[1] && n[1] <= hi)) {
        out.push(n[0].split("_")[0] + " " + n[1].toFixed(1) + " " + n[2] + " outside [" + g(lo) + ", " + g(hi) + "]");
      }
    }
    return out;
  }
  function setup(root) {
    var D = JSON.parse(root.querySelector("script[type='application/json']").textContent);
    var G = D.grid, Z = f32(D.z), SZ = f32(D.sz), PG = D.pg, R3 = PG ? f32(PG.r3) : null, PSZ = PG ? f32(PG.sz) : null,
        VZ = PG ? f32(PG.vz) : null, TR = PG ? f32(PG.tr) : null, PM = D.pm ? f32(D.pm) : null;
    var img = root.querySelector("img.ex-map"), out = root.querySelector(".ex-readout"),
        line = root.querySelector("input.ex-line"), btn = root.querySelector("button.ex-copy"),
        mark = root.querySelector(".ex-mark"), wrap = root.querySelector(".ex-wrap");
    var held = false, n = 0;
    var x0e = G.x0 - G.cell / 2, y0e = G.y0 - G.cell / 2, W = G.cols * G.cell, H = G.rows * G.cell;
    function toXY(ev) {
      var b = img.getBoundingClientRect();
      var fx = (ev.clientX - b.left) / b.width, fy = (ev.clientY - b.top) / b.height;
      return {x: Math.round((x0e + fx * W) * 100) / 100, y: Math.round((y0e + (1 - fy) * H) * 100) / 100,
              fx: fx, fy: fy};
    }
    function evaluate(x, y) {
      var r = {x: x, y: y};
      var z = bilinear(Z, G.rows, G.cols, G.x0, G.y0, G.cell, x, y);
      r.ok = z.ok; r.why = z.why;
      if (!z.ok) { return r; }
      r.z = z.v;
      var rho = Math.hypot(x, y);
      r.az = Math.atan2(x, y) * 180 / Math.PI;
      r.r = (rho - D.kin.dr_mm) / D.kin.r_scale;
      r.h = r.z;
      r.reasons = reach({az: r.az, r: r.r, h: r.h}, D.limits);
      r.reachable = r.reasons.length === 0;
      /* a DEM pick's σ terms are those of its cell (targets.nearest_cell_centre) */
      var xc = G.x0 + G.cell * Math.min(Math.max(Math.floor((x - G.x0) / G.cell + 0.5), 0), G.cols - 1),
          yc = G.y0 + G.cell * Math.min(Math.max(Math.floor((y - G.y0) / G.cell + 0.5), 0), G.rows - 1);
      if (SZ) { var s = bilinear(SZ, G.rows, G.cols, G.x0, G.y0, G.cell, xc, yc); r.dem_sigma = s.ok ? s.v : NaN; }
      if (PG && VZ && TR) {
        /* the pick's own height σ as compute_targets takes it (its cell's), the chain part from the grid */
        r.spread = spread(Z, G.rows, G.cols, G.x0, G.y0, G.cell, x, y);
        var own = Math.max(PG.floor || 0, r.spread, isFinite(r.dem_sigma) ? r.dem_sigma : 0);
        var vz = nearestFinite(VZ, PG.rows, PG.cols, PG.x0, PG.y0, PG.step, x, y),
            tr = nearestFinite(TR, PG.rows, PG.cols, PG.x0, PG.y0, PG.step, x, y);
        r.sz = Math.sqrt(vz + own * own);
        r.r3 = 3 * Math.sqrt(tr + own * own);
      } else if (PG) {
        r.r3 = nearestFinite(R3, PG.rows, PG.cols, PG.x0, PG.y0, PG.step, x, y);
        r.sz = nearestFinite(PSZ, PG.rows, PG.cols, PG.x0, PG.y0, PG.step, x, y);
      }
      if (PM) {   /* dem/placement_3sigma.tif at the nearest cell centre */
        var pc = Math.round((x - G.x0) / G.cell), pr = Math.round((y - G.y0) / G.cell);
        r.pm = (pr >= 0 && pc >= 0 && pr < G.rows && pc < G.cols) ? PM[pr * G.cols + pc] : NaN;
      }
      return r;
    }
    function f(v, d) { return (v === undefined || !isFinite(v)) ? "—" : v.toFixed(d); }
    function show(r) {
      var rows = [["OSKM x, y, z (mm)", f(r.x, 2) + ", " + f(r.y, 2) + ", " + (r.ok ? f(r.z, 2) : "— (" + r.why + ")")]];
      if (r.ok) {
        rows.push(["command az (deg), r (mm), h (mm)", f(r.az, 3) + ", " + f(r.r, 2) + ", " + f(r.h, 2)]);
        rows.push(["reachable", r.reachable ? "yes" : "no — " + r.reasons.join("; ")]);
        rows.push(["DEM height σ (dem_sigma.tif), mm", f(r.dem_sigma, 2)]);
        rows.push(["height σ of a DEM pick here, mm", f(r.sz, 2)]);
        var pass = r.r3 <= D.bound;
        rows.push(["predicted 3σ placement radius, mm",
                   f(r.r3, 2) + (isFinite(r.r3) ? (pass ? " ≤ " : " > ") + g(D.bound) + " mm" : "")]);
        if (PM) {
          rows.push(["placement_3sigma.tif at the nearest cell, mm",
                     isFinite(r.pm) ? f(r.pm, 2) : "— (out of reach or no height)"]);
        }
      }
      out.innerHTML = "";
      for (var i = 0; i < rows.length; i++) {
        var tr = document.createElement("tr"), a = document.createElement("th"), b = document.createElement("td");
        a.textContent = rows[i][0]; b.textContent = rows[i][1]; tr.appendChild(a); tr.appendChild(b); out.appendChild(tr);
      }
      root.dataset.x = r.x; root.dataset.y = r.y; root.dataset.ok = r.ok ? "1" : "0";
      if (r.ok) {
        root.dataset.z = r.z; root.dataset.az = r.az; root.dataset.r = r.r; root.dataset.h = r.h;
        root.dataset.reachable = r.reachable ? "1" : "0";
        root.dataset.r3 = r.r3; root.dataset.sz = r.sz;
        if (PM) { root.dataset.pm = r.pm; }
      }
    }
    function place(p) { mark.style.left = (p.fx * 100) + "%"; mark.style.top = (p.fy * 100) + "%"; mark.hidden = false; }
    img.addEventListener("mousemove", function (ev) { if (!held) { var p = toXY(ev); show(evaluate(p.x, p.y)); } });
    img.addEventListener("click", function (ev) {
      var p = toXY(ev), r = evaluate(p.x, p.y);
      held = true; place(p); show(r); n += 1;
      var id = "E" + String(n).padStart(2, "0");
      line.value = r.ok ? id + ",target," + r.x.toFixed(2) + "," + r.y.toFixed(2) : "(no height here: pick elsewhere)";
      root.dataset.line = line.value;
    });
    wrap.addEventListener("mouseleave", function () { held = held; });
    btn.addEventListener("click", function () {
      line.select();
      try {
        if (navigator.clipboard && window.isSecureContext) { navigator.clipboard.writeText(line.value).catch(function () {}); }
        else { document.execCommand("copy"); }
      } catch (e) { /* selected: the reviewer copies with Ctrl+C */ }
    });
    for (var i = 0; i < D.targets.length; i++) {
      var t = D.targets[i], s = document.createElement("span");
      s.className = "ex-target " + t.verdict;
      s.style.left = ((t.x - x0e) / W * 100) + "%"; s.style.top = ((1 - (t.y - y0e) / H) * 100) + "%";
      s.title = t.id + " (" + t.verdict + ")"; s.textContent = t.id; wrap.appendChild(s);
    }
    root.explorer = {evaluate: evaluate};
  }
  var all = document.querySelectorAll(".explorer");
  for (var i = 0; i < all.length; i++) { setup(all[i]); }
})();
