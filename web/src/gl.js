// The page's one renderer: every delegate of the meeting drawn with WebGL2 into its tile of one
// canvas, as the Python decoder's renderer draws it (decoder/renderer.py, proto/SPEC.md 9.5):
// a textured mesh seen by the model's pinhole camera, depth-tested, with the outline blended
// into the background by quads placed in the vertex shader (which reads the edge ends' current
// positions from a float texture: WebGL2 has no storage buffers).

const VERTEX_SHADER = `#version 300 es
precision highp float;
precision highp int;
uniform mat4 projection;
uniform vec2 viewport;
uniform float edge_width;
uniform float depth_bias;
uniform highp sampler2D positions;
in vec3 in_position;
in vec2 in_uv;
in ivec4 in_edge;
out vec2 v_uv;
out float v_offset;
flat out int v_edge;
vec3 position_of(int i) { return texelFetch(positions, ivec2(i, 0), 0).xyz; }
vec2 window_of(vec4 p) { return (p.xy / p.w * 0.5 + 0.5) * viewport; }
void main() {
  v_uv = in_uv;
  if (in_edge.x < 0) {
    gl_Position = projection * vec4(in_position, 1.0);
    v_offset = 0.0;
    v_edge = 0;
    return;
  }
  vec4 a = projection * vec4(position_of(in_edge.x), 1.0);
  vec4 b = projection * vec4(position_of(in_edge.y), 1.0);
  vec4 c = projection * vec4(position_of(in_edge.z), 1.0);
  vec2 along = normalize(window_of(b) - window_of(a) + vec2(1e-9, 0.0));
  vec2 outwards = vec2(-along.y, along.x);
  if (dot(outwards, window_of(c) - window_of(a)) > 0.0) outwards = -outwards;
  int end = in_edge.w < 2 ? in_edge.x : in_edge.y;
  float offset = (in_edge.w % 2 == 0 ? -0.5 : 0.5) * edge_width;
  vec3 p = position_of(end);
  vec4 clip = projection * vec4(p, 1.0);
  vec4 nearer = projection * vec4(p - vec3(0.0, 0.0, depth_bias), 1.0);
  vec2 w = window_of(clip) + outwards * offset;
  gl_Position = vec4((w / viewport * 2.0 - 1.0) * clip.w, nearer.z / nearer.w * clip.w, clip.w);
  v_offset = offset;
  v_edge = 1;
}`;

const FRAGMENT_SHADER = `#version 300 es
precision highp float;
precision highp int;
uniform sampler2D albedo;
uniform sampler2D detail;
uniform int detailed;
uniform float edge_width;
uniform vec3 background;
in vec2 v_uv;
in float v_offset;
flat in int v_edge;
out vec4 colour;
void main() {
  vec3 rgb = texture(albedo, v_uv).rgb;
  if (detailed == 1) rgb += texture(detail, v_uv).rgb - 128.0 / 255.0;
  if (v_edge == 1) {
    float inside = clamp(0.5 - v_offset / edge_width, 0.0, 1.0);
    colour = vec4(mix(background, rgb, inside), inside);
  } else {
    colour = vec4(rgb, 1.0);
  }
}`;

export const EDGE_WIDTH_PX = 1.5;
export const EDGE_DEPTH_BIAS_CM = 0.5;
export const BACKGROUND = [40, 44, 52];
export const CANVAS_GREY = 30;

/** The OpenGL clip matrix of a pinhole camera (decoder/renderer.py: projection_matrix), column major. */
export function projectionMatrix({ width, height, fx, fy, cx, cy }, near = 1, far = 500) {
  const rows = [
    [(2 * fx) / width, 0, (2 * (cx + 0.5)) / width - 1, 0],
    [0, (-2 * fy) / height, 1 - (2 * (cy + 0.5)) / height, 0],
    [0, 0, (far + near) / (far - near), (-2 * far * near) / (far - near)],
    [0, 0, 1, 0],
  ];
  const out = new Float32Array(16);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) out[c * 4 + r] = rows[r][c];
  return out;
}

/** The camera downscaled by an integer factor (proto/camera.py: Intrinsics.downscaled). */
export function downscaled(camera, factor) {
  if (factor === 1) return camera;
  return {
    width: Math.max(Math.floor(camera.width / factor), 1),
    height: Math.max(Math.floor(camera.height / factor), 1),
    fx: camera.fx / factor,
    fy: camera.fy / factor,
    cx: (camera.cx + 0.5) / factor - 0.5,
    cy: (camera.cy + 0.5) / factor - 0.5,
  };
}

function compile(gl, type, source) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
  return shader;
}

/** One WebGL2 context over a canvas, drawing delegates into rectangles of it. */
export class Renderer {
  constructor(canvas) {
    const gl = canvas.getContext("webgl2", { antialias: false, depth: true, alpha: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    this.canvas = canvas;
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX_SHADER));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
    gl.bindAttribLocation(program, 0, "in_position");
    gl.bindAttribLocation(program, 1, "in_uv");
    gl.bindAttribLocation(program, 2, "in_edge");
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
    this.program = program;
    this.uniforms = Object.fromEntries(
      ["projection", "viewport", "edge_width", "depth_bias", "positions", "albedo", "detail", "detailed", "background"].map((n) => [
        n,
        gl.getUniformLocation(program, n),
      ]),
    );
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  }

  /** GPU objects of one delegate (a Delegate of delegate.js): buffers, textures. */
  prepare(delegate, camera) {
    const gl = this.gl;
    const n = delegate.nVertices;
    const edges = delegate.edges;
    const nQuads = edges.length;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const position = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, position);
    gl.bufferData(gl.ARRAY_BUFFER, 12 * (n + 4 * nQuads), gl.DYNAMIC_DRAW);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
    const uv = new Float32Array(2 * (n + 4 * nQuads));
    uv.set(delegate.uv);
    const edgeRows = new Int32Array(4 * (n + 4 * nQuads)).fill(0);
    for (let i = 0; i < n; i++) edgeRows[4 * i] = -1;
    edges.forEach(([a, b, c], q) => {
      for (let corner = 0; corner < 4; corner++) {
        const v = n + 4 * q + corner;
        const end = corner < 2 ? a : b;
        uv[2 * v] = delegate.uv[2 * end];
        uv[2 * v + 1] = delegate.uv[2 * end + 1];
        edgeRows.set([a, b, c, corner], 4 * v);
      }
    });
    const uvBuffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, uvBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, uv, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(1);
    gl.vertexAttribPointer(1, 2, gl.FLOAT, false, 0, 0);
    const edgeBuffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, edgeBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, edgeRows, gl.STATIC_DRAW);
    gl.enableVertexAttribArray(2);
    gl.vertexAttribIPointer(2, 4, gl.INT, 0, 0);
    const indices = new Uint32Array(delegate.triangles.length + 6 * nQuads);
    indices.set(delegate.triangles);
    for (let q = 0; q < nQuads; q++) {
      const first = n + 4 * q;
      indices.set([0, 1, 2, 1, 3, 2].map((k) => first + k), delegate.triangles.length + 6 * q);
    }
    const index = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, index);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, indices, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    const makeTexture = () => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      return t;
    };
    const albedo = makeTexture();
    const size = delegate.textureSize;
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, size, size, 0, gl.RGBA, gl.UNSIGNED_BYTE, null);
    let detail = null;
    const d = delegate.slot?.detail;
    if (d) {
      detail = makeTexture();
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB8, d.shape[1], d.shape[0], 0, gl.RGB, gl.UNSIGNED_BYTE, d.data);
    }
    const positions = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, positions);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB32F, n, 1, 0, gl.RGB, gl.FLOAT, null);
    const flat = !delegate.slot;
    if (flat) {
      gl.bindTexture(gl.TEXTURE_2D, albedo);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, 1, 1, 0, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array([205, 160, 140, 255]));
    }
    return {
      vao,
      position,
      albedo,
      detail,
      positions,
      nIndices: indices.length,
      nVertices: n,
      camera: downscaled(camera, delegate.downscale),
      vertices: new Float32Array(3 * n),
      buffers: [position, uvBuffer, edgeBuffer, index],
      varies: delegate.slot?.varies ?? false,
    };
  }

  release(gpu) {
    const gl = this.gl;
    gl.deleteVertexArray(gpu.vao);
    for (const b of gpu.buffers) gl.deleteBuffer(b);
    for (const t of [gpu.albedo, gpu.detail, gpu.positions]) if (t) gl.deleteTexture(t);
  }

  /** Clear the whole canvas to the layout's grey. */
  clear() {
    const gl = this.gl;
    gl.disable(gl.SCISSOR_TEST);
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(CANVAS_GREY / 255, CANVAS_GREY / 255, CANVAS_GREY / 255, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  }

  /**
   * Draw a delegate into the canvas rectangle `cell` ({x, y, width, height}, y from the top):
   * `vertices` camera frame (Float32Array n * 3), `texture` the RGBA image when it changed.
   */
  draw(gpu, cell, vertices, texture, size) {
    const gl = this.gl;
    const y = this.canvas.height - cell.y - cell.height;
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(cell.x, y, cell.width, cell.height);
    gl.viewport(cell.x, y, cell.width, cell.height);
    gl.clearColor(BACKGROUND[0] / 255, BACKGROUND[1] / 255, BACKGROUND[2] / 255, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LESS);
    gl.useProgram(this.program);
    gl.bindBuffer(gl.ARRAY_BUFFER, gpu.position);
    gl.bufferSubData(gl.ARRAY_BUFFER, 0, vertices);
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_2D, gpu.positions);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, gpu.nVertices, 1, gl.RGB, gl.FLOAT, vertices);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, gpu.albedo);
    if (texture) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, size, size, gl.RGBA, gl.UNSIGNED_BYTE, texture);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, gpu.detail);
    const u = this.uniforms;
    gl.uniformMatrix4fv(u.projection, false, projectionMatrix(gpu.camera));
    gl.uniform2f(u.viewport, cell.width, cell.height);
    gl.uniform1f(u.edge_width, EDGE_WIDTH_PX * (cell.width / gpu.camera.width));
    gl.uniform1f(u.depth_bias, EDGE_DEPTH_BIAS_CM);
    gl.uniform1i(u.positions, 2);
    gl.uniform1i(u.albedo, 0);
    gl.uniform1i(u.detail, 1);
    gl.uniform1i(u.detailed, gpu.detail ? 1 : 0);
    gl.uniform3f(u.background, BACKGROUND[0] / 255, BACKGROUND[1] / 255, BACKGROUND[2] / 255);
    gl.bindVertexArray(gpu.vao);
    gl.drawElements(gl.TRIANGLES, gpu.nIndices, gl.UNSIGNED_INT, 0);
    gl.bindVertexArray(null);
    gl.disable(gl.SCISSOR_TEST);
  }

  /** The RGB pixels of a canvas rectangle, rows from the top (for tests and the bench). */
  read(cell) {
    const gl = this.gl;
    const out = new Uint8Array(4 * cell.width * cell.height);
    gl.readPixels(cell.x, this.canvas.height - cell.y - cell.height, cell.width, cell.height, gl.RGBA, gl.UNSIGNED_BYTE, out);
    const rgb = new Uint8Array(3 * cell.width * cell.height);
    for (let r = 0; r < cell.height; r++) {
      for (let c = 0; c < cell.width; c++) {
        const from = 4 * ((cell.height - 1 - r) * cell.width + c);
        const to = 3 * (r * cell.width + c);
        rgb[to] = out[from];
        rgb[to + 1] = out[from + 1];
        rgb[to + 2] = out[from + 2];
      }
    }
    return rgb;
  }
}
