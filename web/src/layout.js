// The meeting layout (decoder/layout.py): one canvas of a fixed size, speakers in a grid sorted
// by name, the grid chosen to make the tiles as large as possible, each tile centred in its cell.

export const CANVAS = [1280, 720];
export const HELD_RGB = [255, 176, 0];

/** The tiles of `n` speakers on a canvas [width, height] for tiles of aspect width / height. */
export function layoutCells(n, { canvas = CANVAS, tileAspect = 4 / 3 } = {}) {
  if (n <= 0) return [];
  const [width, height] = canvas;
  let best = [0, 1, n];
  for (let cols = 1; cols <= n; cols++) {
    const rows = Math.ceil(n / cols);
    const scale = Math.min(width / cols / tileAspect, height / rows);
    if (scale > best[0]) best = [scale, cols, rows];
  }
  const [tileH, cols, rows] = best;
  const th = Math.floor(tileH);
  const tw = Math.min(Math.floor(tileH * tileAspect), Math.floor(width / cols));
  const cellW = Math.floor(width / cols);
  const cellH = Math.floor(height / rows);
  return Array.from({ length: n }, (_, i) => {
    const r = Math.floor(i / cols);
    const c = i % cols;
    return { x: c * cellW + Math.floor((cellW - tw) / 2), y: r * cellH + Math.floor((cellH - th) / 2), width: tw, height: th };
  });
}

/** The coarsest integer downscale of a delegate that still has its tile's pixels. */
export function renderDownscale(n, { source, canvas = CANVAS }) {
  const cells = layoutCells(n, { canvas, tileAspect: source[0] / source[1] });
  if (!cells.length) return 1;
  const cell = cells[0];
  return Math.max(1, Math.min(Math.floor(source[0] / Math.max(cell.width, 1)), Math.floor(source[1] / Math.max(cell.height, 1))));
}
