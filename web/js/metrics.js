// The Render page's comparison of a render with the simulator's ground truth (docs/dashboard.md).
//
// Both images are RGBA: alpha 255 where the image shows the object (geometric coverage: the render
// service's ?alpha=true, `lightdome sim truth --alpha`), 0 on the background. The figures, as
// `lightdome evaluate` computes them (render/evaluate.py `scores`):
//   * object PSNR — over the pixels where the render OR the truth shows the object, R, G, B, 8-bit;
//   * SSIM — over the bounding box of those pixels grown by 4 px (at least 7×7, within the image):
//     skimage's structural_similarity per channel (7×7 uniform window, sample covariance, K1 0.01,
//     K2 0.03, data range 255, the mean over windows that lie inside the box), averaged over R, G, B;
//   * whole-frame PSNR — every pixel; the shared black background inflates it.
// Images are {width, height, data} with `data` RGBA, 4 bytes a pixel (ImageData or png.js's decodePng).

export const SSIM_PAD_PX = 4;
export const SSIM_WIN = 7;

/** PSNR in dB from a sum of squared errors over n samples; ∞ when equal, null when n is 0. */
export function psnrOf(se, n) {
  if (!n) return null;
  return se === 0 ? Infinity : 10 * Math.log10(255 * 255 / (se / n));
}

/** Object mask (Uint8Array, 1 = object in a or b) and how many pixels it has. */
export function objectMask(a, b) {
  const n = a.width * a.height, mask = new Uint8Array(n);
  let count = 0;
  for (let i = 0; i < n; i++) {
    if (a.data[4 * i + 3] >= 128 || b.data[4 * i + 3] >= 128) { mask[i] = 1; count++; }
  }
  return { mask, count };
}

/** Bounding box {x0, y0, x1, y1} (exclusive ends) of `mask` grown by `pad`, at least `minSide`; null if empty. */
export function objectBox(mask, width, height, pad = SSIM_PAD_PX, minSide = SSIM_WIN) {
  let x0 = width, y0 = height, x1 = -1, y1 = -1;
  for (let y = 0; y < height; y++) {
    for (let x = 0; x < width; x++) {
      if (mask[y * width + x]) { if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y; }
    }
  }
  if (x1 < 0) return null;
  const span = (lo, hi, n) => { // as render/evaluate.py object_box
    lo = Math.max(lo - pad, 0); hi = Math.min(hi + pad + 1, n);
    const short = minSide - (hi - lo);
    if (short > 0) {
      lo = Math.max(lo - Math.floor((short + 1) / 2), 0); hi = Math.min(hi + Math.floor(short / 2) + 1, n);
      lo = Math.max(Math.min(lo, n - minSide), 0); hi = Math.min(Math.max(hi, lo + minSide), n);
    }
    return [lo, hi];
  };
  const [ya, yb] = span(y0, y1, height), [xa, xb] = span(x0, x1, width);
  return { x0: xa, y0: ya, x1: xb, y1: yb };
}

/** Mean SSIM of channel `c` of a against b over `box` (skimage's structural_similarity, uniform window). */
function ssimChannel(a, b, width, box, c, win) {
  const w = box.x1 - box.x0, hh = box.y1 - box.y0;
  // integral images (one row and column of zeros in front) of x, y, x², y², xy
  const W1 = w + 1, S = Array.from({ length: 5 }, () => new Float64Array(W1 * (hh + 1)));
  for (let y = 0; y < hh; y++) {
    const r = [0, 0, 0, 0, 0];
    for (let x = 0; x < w; x++) {
      const i = 4 * ((box.y0 + y) * width + box.x0 + x) + c;
      const p = a.data[i], q = b.data[i];
      r[0] += p; r[1] += q; r[2] += p * p; r[3] += q * q; r[4] += p * q;
      const o = (y + 1) * W1 + x + 1;
      for (let k = 0; k < 5; k++) S[k][o] = S[k][o - W1] + r[k];
    }
  }
  const np = win * win, cov = np / (np - 1);
  const C1 = (0.01 * 255) ** 2, C2 = (0.03 * 255) ** 2;
  let total = 0, count = 0;
  for (let y = 0; y + win <= hh; y++) {
    for (let x = 0; x + win <= w; x++) {
      const m = S.map((s) => (s[(y + win) * W1 + x + win] - s[y * W1 + x + win] - s[(y + win) * W1 + x] + s[y * W1 + x]) / np);
      const [ux, uy, uxx, uyy, uxy] = m;
      const vx = cov * (uxx - ux * ux), vy = cov * (uyy - uy * uy), vxy = cov * (uxy - ux * uy);
      total += ((2 * ux * uy + C1) * (2 * vxy + C2)) / ((ux * ux + uy * uy + C1) * (vx + vy + C2));
      count++;
    }
  }
  return count ? total / count : null;
}

/** SSIM of a against b over `box`, the mean over R, G, B; null when the box is empty. */
export function ssimBox(a, b, box) {
  if (!box) return null;
  const win = Math.floor(Math.min(SSIM_WIN, box.x1 - box.x0, box.y1 - box.y0) / 2) * 2 + 1; // as evaluate.py
  const vals = [0, 1, 2].map((c) => ssimChannel(a, b, a.width, box, c, win));
  return vals.some((v) => v === null) ? null : (vals[0] + vals[1] + vals[2]) / 3;
}

/**
 * Scores of render `a` against truth `b` (same size): {psnrObject, ssimObject, psnrFrame, objectPixels,
 * box, coverage}. `coverage` is false when neither image carries an alpha channel: then there is no
 * object figure (null), not a whole-frame one passed off as it.
 */
export function scores(a, b) {
  if (a.width !== b.width || a.height !== b.height) throw new Error("the images differ in size");
  const n = a.width * a.height;
  const coverage = Boolean(a.hasAlpha ?? true) || Boolean(b.hasAlpha ?? true);
  const { mask, count } = coverage ? objectMask(a, b) : { mask: new Uint8Array(n), count: 0 };
  let seAll = 0, seObj = 0;
  for (let i = 0; i < n; i++) {
    let se = 0;
    for (let k = 0; k < 3; k++) { const d = a.data[4 * i + k] - b.data[4 * i + k]; se += d * d; }
    seAll += se;
    if (mask[i]) seObj += se;
  }
  const box = count ? objectBox(mask, a.width, a.height) : null;
  return {
    psnrObject: psnrOf(seObj, 3 * count), ssimObject: box ? ssimBox(a, b, box) : null,
    psnrFrame: psnrOf(seAll, 3 * n), objectPixels: count, box, coverage, mask,
  };
}

/** The difference image |a − b| × `gain` into `canvas`; pixels that are object in neither image dark blue. */
export function drawDifference(a, b, mask, canvas, gain = 4) {
  canvas.width = a.width; canvas.height = a.height;
  const g = canvas.getContext("2d");
  const out = g.createImageData(a.width, a.height);
  for (let i = 0; i < a.width * a.height; i++) {
    for (let k = 0; k < 3; k++) out.data[4 * i + k] = Math.min(255, Math.abs(a.data[4 * i + k] - b.data[4 * i + k]) * gain);
    if (mask && !mask[i]) { out.data[4 * i] = 0; out.data[4 * i + 1] = 0; out.data[4 * i + 2] = 40; }
    out.data[4 * i + 3] = 255;
  }
  g.putImageData(out, 0, 0);
}
