// A speaker's delegate on the CPU (proto/SPEC.md section 9.5): the shape with lip contact, the
// mouth interior's vertices and topology, the texture image, and the outline to blend. The
// WebGL2 renderer (gl.js) draws what this computes. Pure: typed arrays in, typed arrays out.

const TAU = 0.1; // SPEC 2.2
const BASE_TEXTURE_SIZE = 256;
export const TEXTURE_SLOTS = ["skin", "tex_lin", "tex_cst"];
const MOUTH_PARTS = ["cavity", "deep", "teeth", "tongue"];
const DEFAULT_MOUTH_RGB = { cavity: [72, 26, 30], deep: [44, 14, 18], teeth: [224, 218, 202], tongue: [150, 62, 66] };
const DEFAULT_GEOMETRY = { teeth_behind_cm: 0.25, upper_teeth_edge_cm: 0.12, lower_teeth_edge_cm: 0.02, cavity_depth_cm: null };
const GEOMETRY_RANGES = {
  teeth_behind_cm: [0.05, 1.5],
  upper_teeth_edge_cm: [-0.5, 0.6],
  lower_teeth_edge_cm: [-0.6, 0.5],
  cavity_depth_cm: [0.5, 8.0],
};
export const FLAT_SKIN = [205, 160, 140];

const asNumbers = (typed) => Array.from(typed, Number);
const sortedGroup = (groups, name) => [...(groups[name] ?? [])].sort((a, b) => a - b);

/** The lip-contact pairs (SPEC 2.2): {upper, lower} point indices. */
export function contactPairs(X0, groups) {
  const inner = new Set(groups.lip_inner ?? []);
  const upperLip = new Set(groups.lip_upper ?? []);
  const lowerLip = new Set(groups.lip_lower ?? []);
  const upper = [...inner].filter((i) => upperLip.has(i) && !lowerLip.has(i)).sort((a, b) => a - b);
  const lowerEdge = [...inner].filter((i) => lowerLip.has(i) && !upperLip.has(i)).sort((a, b) => a - b);
  if (!upper.length || !lowerEdge.length) return { upper: [], lower: [] };
  const lower = upper.map((u) => {
    let best = lowerEdge[0];
    let bestDistance = Infinity;
    for (const l of lowerEdge) {
      const d = Math.abs(X0[3 * u] - X0[3 * l]);
      if (d < bestDistance) {
        bestDistance = d;
        best = l;
      }
    }
    return best;
  });
  return { upper, lower };
}

const contactGap = (g) => (g <= TAU ? 0 : g < 2 * TAU ? 2 * (g - TAU) : g);

/** `shape` (n_points * 3, head frame) with the lips touching where SPEC 2.2 says, in place. */
export function applyContact(shape, pairs) {
  const n = pairs.upper.length;
  if (!n) return shape;
  const half = pairs.upper.map((u, k) => {
    const g = shape[3 * pairs.lower[k] + 1] - shape[3 * u + 1];
    return (g - contactGap(g)) / 2;
  });
  // As numpy's fancy assignment: every new value from the shape before, the last write wins.
  const upperY = pairs.upper.map((u, k) => shape[3 * u + 1] + half[k]);
  const lowerY = pairs.lower.map((l, k) => shape[3 * l + 1] - half[k]);
  pairs.upper.forEach((u, k) => (shape[3 * u + 1] = upperY[k]));
  pairs.lower.forEach((l, k) => (shape[3 * l + 1] = lowerY[k]));
  return shape;
}

function mouthGeometry(metadata) {
  const out = { ...DEFAULT_GEOMETRY };
  const geometry = metadata?.mouth_interior?.geometry;
  if (!geometry || typeof geometry !== "object") return out;
  for (const [key, [low, high]] of Object.entries(GEOMETRY_RANGES)) {
    const v = geometry[key];
    if (typeof v === "number" && Number.isFinite(v) && low <= v && v <= high) out[key] = v;
  }
  return out;
}

function mouthColours(metadata) {
  const out = { ...DEFAULT_MOUTH_RGB };
  const given = metadata?.mouth_interior;
  if (!given || typeof given !== "object") return out;
  for (const part of MOUTH_PARTS) {
    const v = given[part];
    if (Array.isArray(v) && v.length === 3 && v.every((c) => Number.isInteger(c) && c >= 0 && c <= 255)) out[part] = [...v];
  }
  return out;
}

/** The inner-lip ring: lip_inner ordered by angle about its centroid in X0 (x-y plane). */
function innerLipRing(X0, groups) {
  const inner = sortedGroup(groups, "lip_inner");
  if (!inner.length) return inner;
  const cx = inner.reduce((s, i) => s + X0[3 * i], 0) / inner.length;
  const cy = inner.reduce((s, i) => s + X0[3 * i + 1], 0) / inner.length;
  const angle = new Map(inner.map((i) => [i, Math.atan2(X0[3 * i + 1] - cy, X0[3 * i] - cx)]));
  return [...inner].sort((a, b) => angle.get(a) - angle.get(b));
}

/** The upper and lower inner-lip points, each ordered by x in X0 (SPEC 9.5). */
function innerLipHalves(X0, groups) {
  const inner = sortedGroup(groups, "lip_inner");
  const upperLip = new Set(groups.lip_upper ?? []);
  const lowerLip = new Set(groups.lip_lower ?? []);
  let upper = inner.filter((i) => upperLip.has(i));
  let lower = inner.filter((i) => lowerLip.has(i));
  if (upper.length < 2 || lower.length < 2) {
    const cy = inner.length ? inner.reduce((s, i) => s + X0[3 * i + 1], 0) / inner.length : 0;
    upper = inner.filter((i) => X0[3 * i + 1] <= cy);
    lower = inner.filter((i) => X0[3 * i + 1] > cy);
  }
  const byX = (a, b) => X0[3 * a] - X0[3 * b]; // Array.prototype.sort is stable
  return [upper.sort(byX), lower.sort(byX)];
}

function mouthTopology(nRing, nUpper, nLower) {
  const triangles = [];
  const ring = 0;
  const deep = nRing;
  const cap = 2 * nRing;
  for (let k = 0; k < nRing; k++) {
    const j = (k + 1) % nRing;
    triangles.push([ring + k, ring + j, deep + k], [ring + j, deep + j, deep + k], [deep + k, deep + j, cap]);
  }
  let start = cap + 1;
  for (const n of [nUpper, nLower]) {
    for (let k = 0; k < n - 1; k++) {
      const a = start + k;
      const b = start + k + 1;
      triangles.push([a, b, a + n], [b, b + n, a + n]);
    }
    start += 2 * n;
  }
  triangles.push([start, start + 1, start + 2], [start + 1, start + 3, start + 2]);
  const parts = [
    ...new Array(nRing).fill("cavity"),
    ...new Array(nRing + 1).fill("deep"),
    ...new Array(2 * (nUpper + nLower)).fill("teeth"),
    ...new Array(4).fill("tongue"),
  ];
  return { triangles, parts };
}

/** The mouth interior of a model (SPEC 9.5 item 2), or null when it has too few lip points. */
export class MouthInterior {
  static fromModel(model, X0) {
    const groups = model.groups;
    const inner = sortedGroup(groups, "lip_inner");
    const jaw = sortedGroup(groups, "jaw");
    if (inner.length < 6 || !jaw.length) return null;
    return new MouthInterior(model, X0, inner, jaw);
  }

  constructor(model, X0, inner, jaw) {
    const groups = model.groups;
    this.ring = innerLipRing(X0, groups);
    [this.upper, this.lower] = innerLipHalves(X0, groups);
    this.jaw = jaw;
    const lips = sortedGroup(groups, "lips");
    this.lips = lips.length ? lips : inner;
    const { triangles, parts } = mouthTopology(this.ring.length, this.upper.length, this.lower.length);
    this.triangles = triangles;
    this.parts = parts;
    this.colours = mouthColours(model.manifest.metadata);
    const geometry = mouthGeometry(model.manifest.metadata);
    const xs = inner.map((i) => X0[3 * i]);
    const w = Math.max(...xs) - Math.min(...xs);
    this.w = w;
    this.depth = geometry.cavity_depth_cm === null ? 0.5 * w : geometry.cavity_depth_cm;
    this.behind = geometry.teeth_behind_cm;
    const mean = (idx, c) => idx.reduce((s, i) => s + X0[3 * i + c], 0) / idx.length;
    this.jawRest = [mean(jaw, 0), mean(jaw, 1)];
    const band = (edge, top, bottom) => {
      const mx = mean(edge, 0);
      const rows = [];
      for (const offset of [top, bottom]) {
        for (const i of edge) rows.push([mx + 0.85 * (X0[3 * i] - mx), X0[3 * i + 1] + offset]);
      }
      return rows;
    };
    this.upperBand = band(this.upper, geometry.upper_teeth_edge_cm - 0.42, geometry.upper_teeth_edge_cm);
    const lowerEdge = geometry.lower_teeth_edge_cm;
    this.lowerBand = band(this.lower, lowerEdge, lowerEdge + 0.38).map(([x, y]) => [x - this.jawRest[0], y - this.jawRest[1]]);
    const mid = [mean(this.lower, 0) - this.jawRest[0], mean(this.lower, 1) - this.jawRest[1]];
    this.tongue = [
      [-0.3 * w, 0.15, 0.3],
      [0.3 * w, 0.15, 0.3],
      [-0.25 * w, 0.05, 1.3],
      [0.25 * w, 0.05, 1.3],
    ].map(([x, y, z]) => [x + mid[0], y + mid[1], z + this.behind]);
  }

  get nVertices() {
    return this.parts.length;
  }

  /** Texture coordinates: each part's block centre in the texture's last row. */
  uv(size) {
    const v = 1 - 0.5 / size;
    return this.parts.map((p) => [(MOUTH_PARTS.indexOf(p) + 0.5) / MOUTH_PARTS.length, v]);
  }

  /** Write the parts' colours into the last row of an RGBA texture of side `size`. */
  paint(texture, size) {
    MOUTH_PARTS.forEach((name, b) => {
      const [r, g, bl] = this.colours[name];
      const start = Math.floor((b * size) / 4);
      const end = Math.floor(((b + 1) * size) / 4);
      for (let j = start; j < end; j++) {
        const at = 4 * ((size - 1) * size + j);
        texture[at] = r;
        texture[at + 1] = g;
        texture[at + 2] = bl;
      }
    });
  }

  /** The interior's vertices (n * 3) for a shape (head frame), written into `out` at `offset`. */
  vertices(shape, out, offset) {
    let at = offset;
    const put = (x, y, z) => {
      out[at++] = x;
      out[at++] = y;
      out[at++] = z;
    };
    const n = this.ring.length;
    let cx = 0;
    let cy = 0;
    let cz = 0;
    for (const i of this.ring) {
      cx += shape[3 * i];
      cy += shape[3 * i + 1];
      cz += shape[3 * i + 2];
    }
    cx /= n;
    cy /= n;
    cz /= n;
    for (const i of this.ring) put(shape[3 * i], shape[3 * i + 1], shape[3 * i + 2]);
    for (const i of this.ring) {
      put(0.7 * shape[3 * i] + 0.3 * cx, 0.7 * shape[3 * i + 1] + 0.3 * cy, 0.7 * shape[3 * i + 2] + 0.3 * cz + this.depth);
    }
    put(cx, cy + 0.1 * this.w, cz + 1.2 * this.depth);
    let lipZ = -Infinity;
    for (const i of this.lips) lipZ = Math.max(lipZ, shape[3 * i + 2]);
    let jx = 0;
    let jy = 0;
    for (const i of this.jaw) {
      jx += shape[3 * i];
      jy += shape[3 * i + 1];
    }
    jx /= this.jaw.length;
    jy /= this.jaw.length;
    const z = this.behind + lipZ;
    for (const [x, y] of this.upperBand) put(x, y, z);
    for (const [x, y] of this.lowerBand) put(x + jx, y + jy, z);
    for (const [x, y, tz] of this.tongue) put(x + jx, y + jy, tz + lipZ);
  }
}

/** The boundary edges of a mesh (edges of one triangle only): [a, b, c], c the inside vertex. */
export function boundaryEdges(triangles) {
  const count = new Map();
  const rows = [];
  for (const [p, q, r] of triangles) {
    for (const [a, b, c] of [
      [p, q, r],
      [q, r, p],
      [r, p, q],
    ]) {
      const key = a < b ? `${a},${b}` : `${b},${a}`;
      count.set(key, (count.get(key) ?? 0) + 1);
      rows.push([a, b, c, key]);
    }
  }
  return rows.filter((row) => count.get(row[3]) === 1).map(([a, b, c]) => [a, b, c]);
}

/** Texel -> nearest sample (in UV) map of a `size` x `size` texture (SPEC 9.5 item 4). */
export function nearestSampleMap(sampleUv, size) {
  const m = sampleUv.length / 2;
  const cells = 64;
  const buckets = Array.from({ length: cells * cells }, () => []);
  const cellOf = (x) => Math.min(cells - 1, Math.max(0, Math.floor(x * cells)));
  for (let s = 0; s < m; s++) buckets[cellOf(sampleUv[2 * s + 1]) * cells + cellOf(sampleUv[2 * s])].push(s);
  const out = new Int32Array(size * size);
  for (let i = 0; i < size; i++) {
    const v = (i + 0.5) / size;
    for (let j = 0; j < size; j++) {
      const u = (j + 0.5) / size;
      const ci = cellOf(v);
      const cj = cellOf(u);
      let best = -1;
      let bestD = Infinity;
      for (let ring = 0; ring < cells; ring++) {
        // Every sample within `ring` cells has been seen; stop once none nearer can remain.
        for (let a = ci - ring; a <= ci + ring; a++) {
          for (let b = cj - ring; b <= cj + ring; b++) {
            if (a < 0 || b < 0 || a >= cells || b >= cells) continue;
            if (Math.max(Math.abs(a - ci), Math.abs(b - cj)) !== ring) continue;
            for (const s of buckets[a * cells + b]) {
              const du = sampleUv[2 * s] - u;
              const dv = sampleUv[2 * s + 1] - v;
              const d = du * du + dv * dv;
              if (d < bestD || (d === bestD && s < best)) {
                bestD = d;
                best = s;
              }
            }
          }
        }
        if (best >= 0 && Math.sqrt(bestD) <= ring / cells) break;
      }
      out[i * size + j] = best;
    }
  }
  return out;
}

/**
 * Everything a delegate needs besides the GPU: built once per model and delegate size.
 * `shape(alpha)` fills `this.positions` (head frame, the face then the mouth interior) and
 * `texture(alpha)` the RGBA texture image when it follows alpha.
 */
export class Delegate {
  constructor(model, { downscale = 1, mouthInterior = true, smoothOutline = true } = {}) {
    this.model = model;
    this.downscale = downscale;
    const X0 = model.arrays.get("X0").data;
    this.X0 = X0;
    this.MX = model.arrays.get("M_X").data;
    this.k = model.nParams;
    this.nPoints = model.nPoints;
    this.pairs = contactPairs(X0, model.groups);
    const tri = model.arrays.get("triangles").data;
    this.faceTriangles = Array.from({ length: tri.length / 3 }, (_, t) => [tri[3 * t], tri[3 * t + 1], tri[3 * t + 2]]);
    const appearance = model.manifest.appearance ?? {};
    this.slotName = TEXTURE_SLOTS.find((s) => s in appearance) ?? null;
    this.textureSize = Math.max(Math.floor(BASE_TEXTURE_SIZE / downscale), 64);
    this.mouth = mouthInterior && this.slotName ? MouthInterior.fromModel(model, X0) : null;
    const uvFace = model.arrays.get("uv").data;
    const nMouth = this.mouth ? this.mouth.nVertices : 0;
    this.nVertices = this.nPoints + nMouth;
    this.uv = new Float32Array(2 * this.nVertices);
    for (let i = 0; i < 2 * this.nPoints; i++) this.uv[i] = uvFace[i];
    if (this.mouth) this.mouth.uv(this.textureSize).forEach(([u, v], k) => this.uv.set([u, v], 2 * (this.nPoints + k)));
    const triangles = [...this.faceTriangles];
    if (this.mouth) for (const [a, b, c] of this.mouth.triangles) triangles.push([a + this.nPoints, b + this.nPoints, c + this.nPoints]);
    this.triangles = new Uint32Array(triangles.flat());
    this.edges = smoothOutline ? this.outline() : [];
    this.positions = new Float32Array(3 * this.nVertices);
    this.shapeBuffer = new Float64Array(3 * this.nPoints);
    this.slot = this.slotName ? this.parseSlot(appearance[this.slotName]) : null;
  }

  outline() {
    const edges = boundaryEdges(this.faceTriangles);
    if (!this.mouth) return edges;
    const inner = new Set(this.model.groups.lip_inner ?? []);
    return edges.filter(([a, b]) => !(inner.has(a) && inner.has(b)));
  }

  parseSlot(spec) {
    const get = (name) => {
      const a = this.model.arrays.get(`appearance.${this.slotName}.${name}`);
      if (!a) throw new Error(`texture slot ${this.slotName}: missing '${name}'`);
      return a;
    };
    const sampleTriangle = asNumbers(get("sample_triangle").data);
    const bary = get("barycentric").data;
    const I0 = get("I0").data;
    const MI = get("M_I").data;
    const m = sampleTriangle.length;
    const tri = this.model.arrays.get("triangles").data;
    const uv = this.model.arrays.get("uv").data;
    const sampleUv = new Float64Array(2 * m);
    for (let s = 0; s < m; s++) {
      const t = sampleTriangle[s];
      for (let c = 0; c < 3; c++) {
        const vtx = tri[3 * t + c];
        sampleUv[2 * s] += bary[3 * s + c] * uv[2 * vtx];
        sampleUv[2 * s + 1] += bary[3 * s + c] * uv[2 * vtx + 1];
      }
    }
    const detail = this.model.arrays.get(`appearance.${this.slotName}.detail`);
    const size = this.textureSize;
    const slot = {
      kind: spec.kind,
      varies: spec.kind === "tex_lin",
      I0,
      MI,
      m,
      map: nearestSampleMap(sampleUv, size),
      detail: detail && this.downscale <= 1 ? detail : null,
      texture: new Uint8Array(4 * size * size).fill(255),
      colours: new Uint8Array(3 * m),
    };
    return slot;
  }

  /** The head-frame shape of `alpha` with contact, then the mouth interior, into `positions`. */
  shape(alpha) {
    const { X0, MX, k } = this;
    const shape = this.shapeBuffer;
    for (let r = 0; r < 3 * this.nPoints; r++) {
      let v = X0[r];
      for (let j = 0; j < k; j++) v += MX[r * k + j] * alpha[j];
      shape[r] = v;
    }
    applyContact(shape, this.pairs);
    const positions = new Float64Array(3 * this.nVertices);
    positions.set(shape);
    if (this.mouth) this.mouth.vertices(shape, positions, 3 * this.nPoints);
    return positions;
  }

  /** The RGBA texture image of `alpha` (SPEC 9.5 item 4): side `textureSize`, row 0 is v = 0. */
  texture(alpha) {
    const slot = this.slot;
    if (!slot) return null;
    const { I0, MI, m, colours } = slot;
    const k = this.k;
    for (let r = 0; r < 3 * m; r++) {
      let v = I0[r];
      if (slot.varies) for (let j = 0; j < k; j++) v += MI[r * k + j] * alpha[j];
      colours[r] = v <= 0 ? 0 : v >= 255 ? 255 : Math.trunc(v);
    }
    const size = this.textureSize;
    const tex = slot.texture;
    const map = slot.map;
    for (let t = 0; t < size * size; t++) {
      const s = 3 * map[t];
      tex[4 * t] = colours[s];
      tex[4 * t + 1] = colours[s + 1];
      tex[4 * t + 2] = colours[s + 2];
    }
    if (this.mouth) this.mouth.paint(tex, size);
    return tex;
  }
}

/** Rodrigues (SPEC 9.1): the 3x3 rotation matrix (row major) of a rotation vector. */
export function rotationMatrix(r) {
  const [x, y, z] = r;
  const theta = Math.sqrt(x * x + y * y + z * z);
  const K = [0, -z, y, z, 0, -x, -y, x, 0];
  const KK = new Array(9).fill(0);
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let l = 0; l < 3; l++) KK[3 * i + j] += K[3 * i + l] * K[3 * l + j];
  const [a, b] = theta < 1e-8 ? [1, 0.5] : [Math.sin(theta) / theta, (1 - Math.cos(theta)) / (theta * theta)];
  return [0, 1, 2, 3, 4, 5, 6, 7, 8].map((i) => (i % 4 === 0 ? 1 : 0) + a * K[i] + b * KK[i]);
}

/** Camera-frame vertices (Float32Array) of head-frame `positions` under the pose [t, r]. */
export function posed(positions, translation, rotation, out) {
  const R = rotationMatrix(rotation);
  const n = positions.length / 3;
  for (let i = 0; i < n; i++) {
    const x = positions[3 * i];
    const y = positions[3 * i + 1];
    const z = positions[3 * i + 2];
    out[3 * i] = R[0] * x + R[1] * y + R[2] * z + translation[0];
    out[3 * i + 1] = R[3] * x + R[4] * y + R[5] * z + translation[1];
    out[3 * i + 2] = R[6] * x + R[7] * y + R[8] * z + translation[2];
  }
  return out;
}
