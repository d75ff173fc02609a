// Quality report as pictures, drawn on <canvas> from the report JSON.

function setup(canvas, w, h) {
  const dpr = window.devicePixelRatio || 1;
  canvas.width = w * dpr;
  canvas.height = h * dpr;
  canvas.style.aspectRatio = `${w} / ${h}`;
  const g = canvas.getContext("2d");
  g.scale(dpr, dpr);
  g.fillStyle = "#fff";
  g.fillRect(0, 0, w, h);
  g.font = "12px system-ui, sans-serif";
  return g;
}

/** Colour map (viridis-like, 5 stops) for t in [0, 1]. */
export function colour(t) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  t = Math.min(1, Math.max(0, isFinite(t) ? t : 0)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(t)), f = t - i;
  const c = stops[i].map((a, k) => Math.round(a + f * (stops[i + 1][k] - a)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

/** Histogram from {edges: [n+1], counts: [n]} (or counts alone). */
export function histogram(canvas, hist, label = "residual error") {
  const W = 420, H = 220, L = 44, B = 34;
  const g = setup(canvas, W, H);
  const counts = hist?.counts || [];
  const edges = hist?.edges || counts.map((_, i) => i).concat([counts.length]);
  if (!counts.length) { g.fillStyle = "#666"; g.fillText("no histogram in the report", 12, 20); return false; }
  const max = Math.max(...counts, 1);
  const bw = (W - L - 10) / counts.length;
  counts.forEach((c, i) => {
    const bh = (H - B - 10) * (c / max);
    g.fillStyle = colour(0.35);
    g.fillRect(L + i * bw, H - B - bh, Math.max(1, bw - 1), bh);
  });
  g.strokeStyle = "#333";
  g.beginPath(); g.moveTo(L, 10); g.lineTo(L, H - B); g.lineTo(W - 10, H - B); g.stroke();
  g.fillStyle = "#333";
  g.fillText(String(edges[0].toFixed ? edges[0].toFixed(1) : edges[0]), L, H - B + 14);
  const last = edges[edges.length - 1];
  g.fillText(String(last.toFixed ? last.toFixed(1) : last), W - 40, H - B + 14);
  g.fillText(label, L + 60, H - 6);
  g.fillText(String(max), 4, 16);
  return true;
}

/**
 * Rank per patch as a heat map on the texture layout. `layout` gives each patch's cell
 * ({cols, rows, positions: [[col,row],...]}, or uv centres [[u,v],...] in [0,1]); without it the
 * patches are laid out in index order on a square grid.
 */
export function rankHeatmap(canvas, ranks, layout) {
  const W = 420, H = 320;
  const g = setup(canvas, W, H);
  if (!ranks || !ranks.length) { g.fillStyle = "#666"; g.fillText("no ranks in the report", 12, 20); return false; }
  const n = ranks.length;
  const max = Math.max(...ranks, 1);
  if (Array.isArray(layout?.uv)) {
    // unwrapped layout: one square per patch centred at its (u, v)
    const cell = Math.max(4, (W - 60) / Math.ceil(Math.sqrt(n)));
    const pw = W - 60 - cell, ph = H - 20 - cell;
    layout.uv.forEach(([u, v], i) => {
      g.fillStyle = colour(ranks[i] / max);
      g.fillRect(10 + u * pw, 10 + v * ph, Math.ceil(cell), Math.ceil(cell));
    });
    legend(g, W, H, max);
    return true;
  }
  let cols = layout?.cols, rows = layout?.rows, pos = layout?.positions;
  if (!pos) {
    cols = Math.ceil(Math.sqrt(n)); rows = Math.ceil(n / cols);
    pos = ranks.map((_, i) => [i % cols, Math.floor(i / cols)]);
  }
  const cw = (W - 60) / cols, ch = (H - 20) / rows;
  ranks.forEach((r, i) => {
    const [c, rr] = pos[i];
    g.fillStyle = colour(r / max);
    g.fillRect(10 + c * cw, 10 + rr * ch, Math.ceil(cw), Math.ceil(ch));
  });
  legend(g, W, H, max);
  return true;
}

function legend(g, W, H, max) {
  for (let k = 0; k <= 10; k++) {
    g.fillStyle = colour(k / 10);
    g.fillRect(W - 40, H - 20 - k * (H - 40) / 10, 14, (H - 40) / 10 + 1);
  }
  g.fillStyle = "#333";
  g.fillText(String(max), W - 24, 20);
  g.fillText("0", W - 24, H - 12);
}

/**
 * Coverage of a hemisphere: directions as [[theta_deg, phi_deg], ...] (or a {theta_edges, phi_edges,
 * counts} grid) drawn as an orthographic disc seen from the normal: radius sin θ, angle φ.
 */
export function hemisphere(canvas, cov, label) {
  const W = 220, H = 240, R = 95, cx = W / 2, cy = 110;
  const g = setup(canvas, W, H);
  g.strokeStyle = "#999";
  for (const t of [30, 60, 90]) { g.beginPath(); g.arc(cx, cy, R * Math.sin(t * Math.PI / 180), 0, 2 * Math.PI); g.stroke(); }
  g.fillStyle = "#333";
  // ring labels (θ from the normal, at the centre) down the vertical, where the rings are farthest apart
  for (const t of [30, 60, 90]) g.fillText(`${t}°`, cx + 3, cy + R * Math.sin(t * Math.PI / 180) - 2);
  let pts = Array.isArray(cov) ? cov : cov?.directions;
  if (!pts && cov?.counts) {
    pts = [];
    const te = cov.theta_edges, pe = cov.phi_edges;
    cov.counts.forEach((row, i) => row.forEach((c, j) => {
      if (c > 0) pts.push([(te[i] + te[i + 1]) / 2, (pe[j] + pe[j + 1]) / 2, c]);
    }));
  }
  if (!pts || !pts.length) { g.fillText("no coverage data", cx - 50, cy); return false; }
  const maxC = Math.max(...pts.map((p) => p[2] || 1));
  for (const [t, p, c = 1] of pts) {
    const r = R * Math.sin(t * Math.PI / 180), a = p * Math.PI / 180;
    g.fillStyle = colour(0.2 + 0.8 * c / maxC);
    g.beginPath(); g.arc(cx + r * Math.cos(a), cy - r * Math.sin(a), 3, 0, 2 * Math.PI); g.fill();
  }
  return true;
}
