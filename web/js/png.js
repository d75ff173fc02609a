// A small PNG decoder for the images the services send (8-bit grey, RGB or RGBA, not interlaced).
//
// Why not <canvas>: a canvas stores colours premultiplied by alpha, so a pixel with alpha 0 (the
// background of an RGBA render) comes back black whatever its RGB was, and a browser may colour-manage
// what it draws. The metrics on the Render page need the exact 8-bit values the service encoded.
// Inflating uses the browser's DecompressionStream ("deflate" is the zlib format PNG uses).

const SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10];
const CHANNELS = { 0: 1, 2: 3, 6: 4 }; // colour type -> samples per pixel

async function inflate(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate"));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

function paeth(a, b, c) {
  const p = a + b - c, pa = Math.abs(p - a), pb = Math.abs(p - b), pc = Math.abs(p - c);
  return pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
}

/**
 * Decode a PNG (ArrayBuffer or Blob) into {width, height, channels, hasAlpha, data}: `data` is RGBA,
 * 4 bytes a pixel, alpha 255 where the file has none. Throws on what it does not support.
 */
export async function decodePng(input) {
  const buf = new Uint8Array(input instanceof Blob ? await input.arrayBuffer() : input);
  if (SIGNATURE.some((v, i) => buf[i] !== v)) throw new Error("not a PNG");
  const view = new DataView(buf.buffer, buf.byteOffset, buf.byteLength);
  let pos = 8, width = 0, height = 0, depth = 0, type = -1, interlace = 0;
  const idat = [];
  while (pos + 8 <= buf.length) {
    const len = view.getUint32(pos);
    const kind = String.fromCharCode(...buf.subarray(pos + 4, pos + 8));
    const body = buf.subarray(pos + 8, pos + 8 + len);
    if (kind === "IHDR") {
      width = view.getUint32(pos + 8); height = view.getUint32(pos + 12);
      depth = body[8]; type = body[9]; interlace = body[12];
    } else if (kind === "IDAT") idat.push(body);
    else if (kind === "IEND") break;
    pos += 12 + len;
  }
  const ch = CHANNELS[type];
  if (!ch || depth !== 8 || interlace) throw new Error(`unsupported PNG (colour type ${type}, ${depth}-bit${interlace ? ", interlaced" : ""})`);
  const packed = new Uint8Array(idat.reduce((n, b) => n + b.length, 0));
  idat.reduce((off, b) => { packed.set(b, off); return off + b.length; }, 0);
  const raw = await inflate(packed);
  const stride = width * ch;
  if (raw.length < height * (stride + 1)) throw new Error("truncated PNG");
  const px = new Uint8Array(height * stride);
  for (let y = 0; y < height; y++) {
    const f = raw[y * (stride + 1)];
    const src = raw.subarray(y * (stride + 1) + 1, (y + 1) * (stride + 1));
    const row = y * stride, prev = row - stride;
    for (let x = 0; x < stride; x++) {
      const a = x >= ch ? px[row + x - ch] : 0;
      const b = y > 0 ? px[prev + x] : 0;
      const c = x >= ch && y > 0 ? px[prev + x - ch] : 0;
      let v = src[x];
      if (f === 1) v += a;
      else if (f === 2) v += b;
      else if (f === 3) v += (a + b) >> 1;
      else if (f === 4) v += paeth(a, b, c);
      else if (f !== 0) throw new Error(`bad PNG filter ${f}`);
      px[row + x] = v & 255;
    }
  }
  const data = new Uint8ClampedArray(width * height * 4);
  for (let i = 0, j = 0; i < width * height; i++, j += ch) {
    const o = 4 * i;
    if (ch === 1) { data[o] = data[o + 1] = data[o + 2] = px[j]; data[o + 3] = 255; } else {
      data[o] = px[j]; data[o + 1] = px[j + 1]; data[o + 2] = px[j + 2]; data[o + 3] = ch === 4 ? px[j + 3] : 255;
    }
  }
  return { width, height, channels: ch, hasAlpha: ch === 4, data };
}
