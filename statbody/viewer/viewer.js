// statbody body-model viewer: plain WebGL, no dependencies. Written for statbody (MIT).
//
// The model math mirrors formats.BodyAsset.evaluate:
//   rest vertices  v = mean + sum_i b_i * basis_i            (basis_i = sqrt(lambda_i) e_i, b in sigma)
//   rest joints    j = R v                                   (sparse CSR regressor)
//   local rotation L_j = rodrigues(O_j theta_j)              (O_j = rest frame, columns = local axes)
//   world          G_0 = [L_0 | j_0],  G_j = G_parent [L_j | j_j - j_parent]
//   skinning       v' = sum_j w_j (G_j [I | -j_j]) v
// Lengths are metres; the asset frame is +Z up with the subject facing -Y.
(function () {
  "use strict";

  const DATA = JSON.parse(document.getElementById("statbody-data").textContent);

  function decode(text, Type) {
    const bin = atob(text);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // ------------------------------------------------------------------ the model
  const K = DATA.n_vertices, T = DATA.n_components, J = DATA.joint_names.length;
  const MEAN = decode(DATA.mean, Float32Array);
  const BASIS = decode(DATA.basis, Float32Array);
  const FACES = decode(DATA.faces, Uint32Array);
  const FRAMES = decode(DATA.joint_frames, Float32Array);
  const LIMITS = decode(DATA.joint_limits, Float32Array);
  const PARENTS = DATA.joint_parents;
  const R_PTR = DATA.regressor_indptr;
  const R_IDX = decode(DATA.regressor_indices, Uint32Array);
  const R_W = decode(DATA.regressor_weights, Float32Array);
  const NI = DATA.skin_influences;
  const S_IDX = decode(DATA.skin_indices, Uint32Array);
  const S_W = decode(DATA.skin_weights, Float32Array);
  const LM_NAMES = DATA.landmark_names;
  const LM_FACES = decode(DATA.landmark_faces, Uint32Array);
  const LM_BARY = decode(DATA.landmark_barycentrics, Float32Array);
  const NAME_INDEX = {};
  DATA.joint_names.forEach((n, i) => { NAME_INDEX[n] = i; });

  function shapedVertices(b) {
    const v = new Float64Array(3 * K);
    for (let i = 0; i < 3 * K; i++) v[i] = MEAN[i];
    for (let c = 0; c < T; c++) {
      const w = b[c];
      if (w === 0) continue;
      const off = c * 3 * K;
      for (let i = 0; i < 3 * K; i++) v[i] += w * BASIS[off + i];
    }
    return v;
  }

  function regressJoints(v) {
    const out = new Float64Array(3 * J);
    for (let j = 0; j < J; j++) {
      let x = 0, y = 0, z = 0;
      for (let p = R_PTR[j]; p < R_PTR[j + 1]; p++) {
        const k = R_IDX[p], w = R_W[p];
        x += w * v[3 * k]; y += w * v[3 * k + 1]; z += w * v[3 * k + 2];
      }
      out[3 * j] = x; out[3 * j + 1] = y; out[3 * j + 2] = z;
    }
    return out;
  }

  function rodrigues(ax, ay, az) { // row-major 3x3, same formula as formats.asset.rodrigues
    const angle = Math.sqrt(ax * ax + ay * ay + az * az);
    if (angle < 1e-12) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
    const x = ax / angle, y = ay / angle, z = az / angle;
    const s = Math.sin(angle), c = Math.cos(angle), t = 1 - c;
    return [c + t * x * x, t * x * y - s * z, t * x * z + s * y,
      t * x * y + s * z, c + t * y * y, t * y * z - s * x,
      t * x * z - s * y, t * y * z + s * x, c + t * z * z];
  }

  function mul3(a, b) {
    const r = new Array(9);
    for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) {
      r[3 * i + k] = a[3 * i] * b[k] + a[3 * i + 1] * b[3 + k] + a[3 * i + 2] * b[6 + k];
    }
    return r;
  }

  function apply3(m, x, y, z) {
    return [m[0] * x + m[1] * y + m[2] * z, m[3] * x + m[4] * y + m[5] * z, m[6] * x + m[7] * y + m[8] * z];
  }

  // Posed vertices (3K) and joints (3J) for rest vertices/joints and a pose (3J axis-angle, joint frames).
  function poseBody(vRest, jRest, pose) {
    const rot = new Array(J), pos = new Array(J);
    for (let j = 0; j < J; j++) {
      const o = FRAMES.subarray(9 * j, 9 * j + 9);
      const t0 = pose[3 * j], t1 = pose[3 * j + 1], t2 = pose[3 * j + 2];
      const local = rodrigues(o[0] * t0 + o[1] * t1 + o[2] * t2, o[3] * t0 + o[4] * t1 + o[5] * t2,
        o[6] * t0 + o[7] * t1 + o[8] * t2);
      const p = PARENTS[j];
      if (p < 0) {
        rot[j] = local;
        pos[j] = [jRest[3 * j], jRest[3 * j + 1], jRest[3 * j + 2]];
      } else {
        rot[j] = mul3(rot[p], local);
        const d = apply3(rot[p], jRest[3 * j] - jRest[3 * p], jRest[3 * j + 1] - jRest[3 * p + 1], jRest[3 * j + 2] - jRest[3 * p + 2]);
        pos[j] = [d[0] + pos[p][0], d[1] + pos[p][1], d[2] + pos[p][2]];
      }
    }
    const A = new Float64Array(12 * J); // row-major 3x4 skinning transforms G_j [I | -rest_j]
    for (let j = 0; j < J; j++) {
      const r = rot[j];
      const rj = apply3(r, jRest[3 * j], jRest[3 * j + 1], jRest[3 * j + 2]);
      for (let row = 0; row < 3; row++) {
        A[12 * j + 4 * row] = r[3 * row]; A[12 * j + 4 * row + 1] = r[3 * row + 1]; A[12 * j + 4 * row + 2] = r[3 * row + 2];
        A[12 * j + 4 * row + 3] = pos[j][row] - rj[row];
      }
    }
    const out = new Float64Array(3 * K);
    const m = new Float64Array(12);
    for (let k = 0; k < K; k++) {
      m.fill(0);
      for (let s = 0; s < NI; s++) {
        const w = S_W[k * NI + s];
        if (w === 0) continue;
        const a = 12 * S_IDX[k * NI + s];
        for (let e = 0; e < 12; e++) m[e] += w * A[a + e];
      }
      const x = vRest[3 * k], y = vRest[3 * k + 1], z = vRest[3 * k + 2];
      out[3 * k] = m[0] * x + m[1] * y + m[2] * z + m[3];
      out[3 * k + 1] = m[4] * x + m[5] * y + m[6] * z + m[7];
      out[3 * k + 2] = m[8] * x + m[9] * y + m[10] * z + m[11];
    }
    const joints = new Float64Array(3 * J);
    for (let j = 0; j < J; j++) { joints[3 * j] = pos[j][0]; joints[3 * j + 1] = pos[j][1]; joints[3 * j + 2] = pos[j][2]; }
    return { vertices: out, joints: joints };
  }

  function vertexNormals(v) {
    const n = new Float32Array(3 * K);
    for (let f = 0; f < FACES.length; f += 3) {
      const a = 3 * FACES[f], b = 3 * FACES[f + 1], c = 3 * FACES[f + 2];
      const ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
      const wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
      const nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
      for (const i of [a, b, c]) { n[i] += nx; n[i + 1] += ny; n[i + 2] += nz; }
    }
    for (let i = 0; i < 3 * K; i += 3) {
      const l = Math.hypot(n[i], n[i + 1], n[i + 2]) || 1;
      n[i] /= l; n[i + 1] /= l; n[i + 2] /= l;
    }
    return n;
  }

  function landmarks(v) {
    const out = {};
    for (let l = 0; l < LM_NAMES.length; l++) {
      const f = 3 * LM_FACES[l];
      const p = [0, 0, 0];
      for (let c = 0; c < 3; c++) {
        const k = 3 * FACES[f + c], w = LM_BARY[3 * l + c];
        p[0] += w * v[k]; p[1] += w * v[k + 1]; p[2] += w * v[k + 2];
      }
      out[LM_NAMES[l]] = p;
    }
    return out;
  }

  // ------------------------------------------------------------------ measurements (rest posture)
  // The definitions of formats.measure (docs/measurements.md), with its parameters from DATA.measure;
  // tests/test_viewer.py checks that these numbers equal the Python ones.
  const MP = DATA.measure.parameters;
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const crossV = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const unit = (a) => scale(a, 1 / Math.hypot(a[0], a[1], a[2]));
  const dist = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);

  // Turn the body about +Z so that its left (acromion + ASIS + trochanterion, left minus right) is +X and
  // the ASIS midpoint is at x = y = 0 (posture.heading_transform).
  function headingNormalised(v, L) {
    const left = [0, 0, 0];
    for (const n of ["acromion", "asis", "trochanterion"]) {
      const d = sub(L[n + "_l"], L[n + "_r"]);
      left[0] += d[0]; left[1] += d[1];
    }
    const a = Math.atan2(left[1], left[0]), c = Math.cos(-a), s = Math.sin(-a);
    const m = scale(add(L.asis_l, L.asis_r), 0.5);
    const tx = -(c * m[0] - s * m[1]), ty = -(s * m[0] + c * m[1]);
    const f = (p) => [c * p[0] - s * p[1] + tx, s * p[0] + c * p[1] + ty, p[2]];
    const out = new Float64Array(v.length);
    for (let k = 0; k < K; k++) {
      const q = f([v[3 * k], v[3 * k + 1], v[3 * k + 2]]);
      out[3 * k] = q[0]; out[3 * k + 1] = q[1]; out[3 * k + 2] = q[2];
    }
    const LL = {};
    for (const n in L) LL[n] = f(L[n]);
    return [out, LL];
  }

  // In-plane axes as formats.sections.MeshSections.loop: e1 = unit(n x (x or y axis)), e2 = n x e1.
  function planeBasis(n) {
    const e1 = unit(crossV(n, Math.abs(n[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0]));
    return [e1, crossV(n, e1)];
  }

  // The plane section's closed loops as lists of 3-D points (in order around each loop).
  function planeLoops(v, origin, n) {
    const d = new Float64Array(K);
    for (let k = 0; k < K; k++) {
      const x = (v[3 * k] - origin[0]) * n[0] + (v[3 * k + 1] - origin[1]) * n[1] + (v[3 * k + 2] - origin[2]) * n[2];
      d[k] = x === 0 ? 1e-12 : x;
    }
    const point = new Map(), links = new Map();
    const key = (a, b) => (a < b ? a * K + b : b * K + a);
    const cross = (a, b) => {
      const k = key(a, b);
      if (!point.has(k)) {
        const t = d[a] / (d[a] - d[b]);
        point.set(k, [0, 1, 2].map((c) => v[3 * a + c] + t * (v[3 * b + c] - v[3 * a + c])));
      }
      return k;
    };
    for (let f = 0; f < FACES.length; f += 3) {
      const hits = [];
      for (let e = 0; e < 3; e++) {
        const a = FACES[f + e], b = FACES[f + (e + 1) % 3];
        if ((d[a] > 0) !== (d[b] > 0)) hits.push(cross(a, b));
      }
      if (hits.length === 2) {
        for (const [p, q] of [[hits[0], hits[1]], [hits[1], hits[0]]]) {
          if (!links.has(p)) links.set(p, []);
          links.get(p).push(q);
        }
      }
    }
    const loops = [], seen = new Set();
    for (const start of links.keys()) {
      if (seen.has(start)) continue;
      const loop = [];
      let prev = -1, cur = start;
      while (cur !== undefined && !seen.has(cur)) {
        seen.add(cur);
        loop.push(point.get(cur));
        const next = links.get(cur).find((q) => q !== prev && !seen.has(q));
        prev = cur; cur = next;
      }
      if (loop.length >= 3) loops.push(loop);
    }
    return loops;
  }

  function hullPerimeter(points) { // convex hull (monotone chain): what a tape measure spans
    const p = points.slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
    if (p.length < 3) return NaN;
    const crossZ = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    const lower = [], upper = [];
    for (const q of p) { while (lower.length >= 2 && crossZ(lower[lower.length - 2], lower[lower.length - 1], q) <= 0) lower.pop(); lower.push(q); }
    for (let i = p.length - 1; i >= 0; i--) { const q = p[i]; while (upper.length >= 2 && crossZ(upper[upper.length - 2], upper[upper.length - 1], q) <= 0) upper.pop(); upper.push(q); }
    const hull = lower.slice(0, -1).concat(upper.slice(0, -1));
    let len = 0;
    for (let i = 0; i < hull.length; i++) { const a = hull[i], b = hull[(i + 1) % hull.length]; len += Math.hypot(b[0] - a[0], b[1] - a[1]); }
    return len;
  }

  // Convex girth of the section loop the hint selects: the largest loop containing it, else the nearest
  // (formats.sections.MeshSections.loop); keepX = [sign, x0] keeps the points with sign * (x - x0) >= 0.
  function girth(v, origin, normal, hint, keepX) {
    const n = unit(normal), [e1, e2] = planeBasis(n);
    const h = sub(hint, origin), hx = dot(h, e1), hy = dot(h, e2);
    let best = null, bestArea = -1, nearest = null, nearestDist = Infinity;
    for (const loop of planeLoops(v, origin, n)) {
      const q2 = loop.map((p) => { const r = sub(p, origin); return [dot(r, e1), dot(r, e2)]; });
      let area = 0, crossings = 0, dmin = Infinity;
      for (let i = 0; i < q2.length; i++) {
        const a = q2[i], b = q2[(i + 1) % q2.length];
        area += a[0] * b[1] - b[0] * a[1];
        if ((a[1] > hy) !== (b[1] > hy) && a[0] + (hy - a[1]) * (b[0] - a[0]) / (b[1] - a[1]) > hx) crossings++;
        dmin = Math.min(dmin, Math.hypot((a[0] + b[0]) / 2 - hx, (a[1] + b[1]) / 2 - hy));
      }
      area = Math.abs(area) / 2;
      if (area <= 1e-12) continue;
      if (crossings % 2 === 1 && area > bestArea) { best = [loop, q2]; bestArea = area; }
      if (dmin < nearestDist) { nearest = [loop, q2]; nearestDist = dmin; }
    }
    const chosen = best || nearest;
    if (!chosen) return NaN;
    const [loop, q2] = chosen;
    const pts = keepX ? q2.filter((_, i) => keepX[0] * (loop[i][0] - keepX[1]) >= 0) : q2;
    return hullPerimeter(pts);
  }

  // The lowest downward-facing surface point straight above (x, y), or null (measure.crotch_point).
  function crotchPoint(v, x, y) {
    let best = Infinity;
    for (let f = 0; f < FACES.length; f += 3) {
      const a = 3 * FACES[f], b = 3 * FACES[f + 1], c = 3 * FACES[f + 2];
      const nz = (v[b] - v[a]) * (v[c + 1] - v[a + 1]) - (v[b + 1] - v[a + 1]) * (v[c] - v[a]);
      if (!(nz < 0)) continue;
      const w1 = ((x - v[a]) * (v[c + 1] - v[a + 1]) - (y - v[a + 1]) * (v[c] - v[a])) / nz;
      const w2 = ((v[b] - v[a]) * (y - v[a + 1]) - (v[b + 1] - v[a + 1]) * (x - v[a])) / nz;
      if (w1 >= 0 && w2 >= 0 && w1 + w2 <= 1) best = Math.min(best, v[a + 2] + w1 * (v[b + 2] - v[a + 2]) + w2 * (v[c + 2] - v[a + 2]));
    }
    return best < Infinity ? [x, y, best] : null;
  }

  function measurements(v0) {
    const [v, L] = headingNormalised(v0, landmarks(v0));
    const m = {}, up = [0, 0, 1];
    let zmin = Infinity, zmax = -Infinity;
    for (let k = 0; k < K; k++) { const z = v[3 * k + 2]; if (z < zmin) zmin = z; if (z > zmax) zmax = z; }
    m.stature = zmax - zmin;
    const midAsis = scale(add(L.asis_l, L.asis_r), 0.5);
    const back = add(midAsis, [0, MP.torso_hint_back_m, 0]);
    const torso = (z, hint) => girth(v, [0, 0, z], up, [hint[0], hint[1], z]);
    const trochZ = 0.5 * (L.trochanterion_l[2] + L.trochanterion_r[2]);
    const base = scale(add(L.cervicale, L.suprasternale), 0.5);
    const axis = sub(L.vertex, base), neckO = add(base, scale(axis, MP.neck_fraction));
    const crotch = crotchPoint(v, 0.5 * (L.trochanterion_l[0] + L.trochanterion_r[0]), 0.5 * (L.trochanterion_l[1] + L.trochanterion_r[1]));
    const thighs = [], arms = [];
    for (const [s, sign] of [["_l", 1], ["_r", -1]]) {
      const mid = scale(add(L["acromion" + s], L["radiale" + s]), 0.5);
      arms.push(girth(v, mid, sub(L["radiale" + s], L["acromion" + s]), mid));
      if (crotch) {
        const z = crotch[2] - MP.thigh_below_crotch_m, t = L["trochanterion" + s];
        thighs.push(girth(v, [0, 0, z], up, [0.5 * (crotch[0] + t[0]), 0.5 * (crotch[1] + t[1]), z], [sign, crotch[0]]));
      }
    }
    const mean = (a) => (a.length ? a.reduce((x, y) => x + y, 0) / a.length : NaN);
    m.crotch_height = crotch ? crotch[2] - zmin : NaN;
    m.trochanterion_height = trochZ - zmin;
    m.biacromial_breadth = dist(L.acromion_l, L.acromion_r);
    m.arm_length = mean(["_l", "_r"].map((s) => dist(L["acromion" + s], L["radiale" + s]) + dist(L["radiale" + s], L["stylion" + s])));
    m.neck_girth = girth(v, neckO, axis, neckO);
    const zo = L.omphalion[2], zs = L.suprasternale[2];
    m.chest_girth = torso(zo + MP.chest_fraction * (zs - zo), base);
    m.waist_girth = torso(zo, back);
    m.hip_girth = torso(0.5 * (midAsis[2] + trochZ), back);
    m.thigh_girth = mean(thighs);
    m.upper_arm_girth = mean(arms);
    let vol = 0;
    for (let f = 0; f < FACES.length; f += 3) {
      const a = 3 * FACES[f], b = 3 * FACES[f + 1], c = 3 * FACES[f + 2];
      vol += v[a] * (v[b + 1] * v[c + 2] - v[b + 2] * v[c + 1]) + v[a + 1] * (v[b + 2] * v[c] - v[b] * v[c + 2])
        + v[a + 2] * (v[b] * v[c + 1] - v[b + 1] * v[c]);
    }
    m.volume = 1000 * vol / 6;
    return m;
  }

  const MEASURES = DATA.measure.names; // [name, label, unit] in the order of measurements.csv

  // ------------------------------------------------------------------ state
  const state = {
    b: new Float64Array(T),
    pose: new Float64Array(3 * J),
    rest: null, restJoints: null, posed: null, measures: null,
    showSkeleton: true, showLandmarks: false, showMesh: true,
    yaw: 0, pitch: 0.12, distance: 0, target: [0, 0, 0.85], pan: [0, 0],
  };

  function update(shapeChanged) {
    if (shapeChanged || !state.rest) {
      state.rest = shapedVertices(state.b);
      state.restJoints = regressJoints(state.rest);
      state.measures = measurements(state.rest);
      showMeasures();
    }
    state.posed = poseBody(state.rest, state.restJoints, state.pose);
    // stand the posed body on the floor (display only)
    let zmin = Infinity;
    for (let k = 0; k < K; k++) zmin = Math.min(zmin, state.posed.vertices[3 * k + 2]);
    state.ground = zmin;
    requestDraw();
  }

  // ------------------------------------------------------------------ WebGL
  const canvas = document.getElementById("view");
  const gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true }) ||
    canvas.getContext("webgl", { antialias: true, preserveDrawingBuffer: true });
  if (!gl) {
    document.getElementById("status").textContent = "This browser has no WebGL; the model cannot be drawn.";
    throw new Error("statbody viewer: WebGL is not available");
  }
  const isGL2 = typeof WebGL2RenderingContext !== "undefined" && gl instanceof WebGL2RenderingContext;
  if (!isGL2 && !gl.getExtension("OES_element_index_uint")) {
    document.getElementById("status").textContent = "This browser's WebGL lacks 32-bit indices.";
    throw new Error("statbody viewer: OES_element_index_uint is not available");
  }

  function compile(vs, fs) {
    const prog = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const sh = gl.createShader(type);
      gl.shaderSource(sh, src);
      gl.compileShader(sh);
      if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(sh));
      gl.attachShader(prog, sh);
    }
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(prog));
    return prog;
  }

  const meshProg = compile(
    "attribute vec3 a_pos; attribute vec3 a_nrm; uniform mat4 u_mvp; varying vec3 v_nrm;" +
    "void main() { v_nrm = a_nrm; gl_Position = u_mvp * vec4(a_pos, 1.0); }",
    "precision mediump float; varying vec3 v_nrm; uniform vec3 u_color; uniform vec3 u_eye;" +
    "void main() { vec3 n = normalize(v_nrm); vec3 l1 = normalize(vec3(-0.4, -0.8, 0.6)); vec3 l2 = normalize(vec3(0.6, 0.5, 0.3));" +
    " float d = max(dot(n, l1), 0.0) * 0.75 + max(dot(n, l2), 0.0) * 0.3 + 0.5 * (0.5 + 0.5 * n.z) * 0.45;" +
    " gl_FragColor = vec4(u_color * (0.18 + d), 1.0); }");
  const lineProg = compile(
    "attribute vec3 a_pos; uniform mat4 u_mvp; uniform float u_size; void main() { gl_PointSize = u_size; gl_Position = u_mvp * vec4(a_pos, 1.0); }",
    "precision mediump float; uniform vec3 u_color; void main() { gl_FragColor = vec4(u_color, 1.0); }");

  const buffers = { pos: gl.createBuffer(), nrm: gl.createBuffer(), idx: gl.createBuffer(), lines: gl.createBuffer() };
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.idx);
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, FACES, gl.STATIC_DRAW);

  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }
  function lookAt(eye, c, up) {
    let zx = eye[0] - c[0], zy = eye[1] - c[1], zz = eye[2] - c[2];
    let l = Math.hypot(zx, zy, zz); zx /= l; zy /= l; zz /= l;
    let xx = up[1] * zz - up[2] * zy, xy = up[2] * zx - up[0] * zz, xz = up[0] * zy - up[1] * zx;
    l = Math.hypot(xx, xy, xz); xx /= l; xy /= l; xz /= l;
    const yx = zy * xz - zz * xy, yy = zz * xx - zx * xz, yz = zx * xy - zy * xx;
    return [xx, yx, zx, 0, xy, yy, zy, 0, xz, yz, zz, 0,
      -(xx * eye[0] + xy * eye[1] + xz * eye[2]), -(yx * eye[0] + yy * eye[1] + yz * eye[2]), -(zx * eye[0] + zy * eye[1] + zz * eye[2]), 1];
  }
  function mul4(a, b) { // column-major a * b
    const r = new Float32Array(16);
    for (let c = 0; c < 4; c++) for (let row = 0; row < 4; row++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + row] * b[c * 4 + k];
      r[c * 4 + row] = s;
    }
    return r;
  }

  function camera() {
    const d = state.distance, cp = Math.cos(state.pitch);
    const right = [Math.cos(state.yaw), Math.sin(state.yaw), 0];
    const t = [state.target[0] + right[0] * state.pan[0], state.target[1] + right[1] * state.pan[0], state.target[2] + state.pan[1]];
    const eye = [t[0] + d * Math.sin(state.yaw) * cp, t[1] - d * Math.cos(state.yaw) * cp, t[2] + d * Math.sin(state.pitch)];
    return { eye: eye, view: lookAt(eye, t, [0, 0, 1]) };
  }

  function drawLines(mvp, data, mode, color, size) {
    gl.useProgram(lineProg);
    gl.bindBuffer(gl.ARRAY_BUFFER, buffers.lines);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.DYNAMIC_DRAW);
    const loc = gl.getAttribLocation(lineProg, "a_pos");
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
    gl.uniformMatrix4fv(gl.getUniformLocation(lineProg, "u_mvp"), false, mvp);
    gl.uniform3fv(gl.getUniformLocation(lineProg, "u_color"), color);
    gl.uniform1f(gl.getUniformLocation(lineProg, "u_size"), size || 1);
    gl.drawArrays(mode, 0, data.length / 3);
    gl.disableVertexAttribArray(loc);
  }

  let drawPending = false;
  let frames = 0;
  function requestDraw() {
    if (!drawPending) { drawPending = true; requestAnimationFrame(draw); }
  }

  function draw() {
    drawPending = false;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.11, 0.12, 0.14, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const cam = camera();
    const proj = perspective(0.6, w / h, 0.05, 50);
    const mvp = mul4(proj, cam.view);
    const g = state.ground;
    const verts = new Float32Array(3 * K);
    for (let k = 0; k < K; k++) {
      verts[3 * k] = state.posed.vertices[3 * k];
      verts[3 * k + 1] = state.posed.vertices[3 * k + 1];
      verts[3 * k + 2] = state.posed.vertices[3 * k + 2] - g;
    }
    // floor grid (1 m, 10 cm cells)
    const grid = [];
    for (let i = -10; i <= 10; i++) {
      const s = i * 0.1;
      grid.push(-1, s, 0, 1, s, 0, s, -1, 0, s, 1, 0);
    }
    drawLines(mvp, new Float32Array(grid), gl.LINES, [0.25, 0.27, 0.3]);
    if (state.showMesh) {
      gl.useProgram(meshProg);
      const pl = gl.getAttribLocation(meshProg, "a_pos"), nl = gl.getAttribLocation(meshProg, "a_nrm");
      gl.bindBuffer(gl.ARRAY_BUFFER, buffers.pos);
      gl.bufferData(gl.ARRAY_BUFFER, verts, gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(pl);
      gl.vertexAttribPointer(pl, 3, gl.FLOAT, false, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, buffers.nrm);
      gl.bufferData(gl.ARRAY_BUFFER, vertexNormals(verts), gl.DYNAMIC_DRAW);
      gl.enableVertexAttribArray(nl);
      gl.vertexAttribPointer(nl, 3, gl.FLOAT, false, 0, 0);
      gl.uniformMatrix4fv(gl.getUniformLocation(meshProg, "u_mvp"), false, mvp);
      gl.uniform3fv(gl.getUniformLocation(meshProg, "u_color"), [0.86, 0.72, 0.62]);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers.idx);
      gl.drawElements(gl.TRIANGLES, FACES.length, gl.UNSIGNED_INT, 0);
      gl.disableVertexAttribArray(pl);
      gl.disableVertexAttribArray(nl);
    }
    gl.disable(gl.DEPTH_TEST); // overlays stay visible through the body
    const jp = state.posed.joints;
    if (state.showSkeleton) {
      const bones = [];
      for (let j = 0; j < J; j++) {
        const p = PARENTS[j];
        if (p >= 0) bones.push(jp[3 * p], jp[3 * p + 1], jp[3 * p + 2] - g, jp[3 * j], jp[3 * j + 1], jp[3 * j + 2] - g);
      }
      drawLines(mvp, new Float32Array(bones), gl.LINES, [1.0, 0.55, 0.1]);
      const pts = new Float32Array(3 * J);
      for (let j = 0; j < J; j++) { pts[3 * j] = jp[3 * j]; pts[3 * j + 1] = jp[3 * j + 1]; pts[3 * j + 2] = jp[3 * j + 2] - g; }
      drawLines(mvp, pts, gl.POINTS, [1.0, 0.8, 0.2], 7 * dpr);
    }
    if (state.showLandmarks) {
      const L = landmarks(state.posed.vertices);
      const pts = [];
      for (const n of LM_NAMES) pts.push(L[n][0], L[n][1], L[n][2] - g);
      drawLines(mvp, new Float32Array(pts), gl.POINTS, [0.3, 0.75, 1.0], 6 * dpr);
    }
    frames++;
  }

  // ------------------------------------------------------------------ UI
  const $ = (id) => document.getElementById(id);
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function showMeasures() {
    const table = $("measurements");
    table.textContent = "";
    for (const [key, label, unit] of MEASURES) {
      const value = state.measures[key];
      const tr = el("tr");
      tr.appendChild(el("th", {}, label));
      const text = value === undefined || Number.isNaN(value) ? "n/a" : unit === "L" ? value.toFixed(1) + " L" : (100 * value).toFixed(1) + " cm";
      tr.appendChild(el("td", { id: "m-" + key }, text));
      table.appendChild(tr);
    }
    $("stature").textContent = (1000 * state.measures.stature).toFixed(0) + " mm";
  }

  function buildShapeSliders() {
    const box = $("shape-sliders");
    for (let i = 0; i < T; i++) {
      const row = el("div", { class: "slider" });
      const pct = (100 * (DATA.explained_variance_ratio[i] || 0)).toFixed(1);
      row.appendChild(el("label", { for: "pc" + i, title: pct + "% of the variance" }, "pc" + String(i).padStart(2, "0") + " (" + pct + "%)"));
      const input = el("input", { type: "range", id: "pc" + i, min: "-3", max: "3", step: "0.01", value: "0" });
      const out = el("output", { id: "pc" + i + "-value" }, "0.00");
      input.addEventListener("input", () => {
        state.b[i] = parseFloat(input.value);
        out.textContent = state.b[i].toFixed(2);
        update(true);
      });
      row.appendChild(input); row.appendChild(out);
      box.appendChild(row);
    }
  }

  function setShape(values) {
    for (let i = 0; i < T; i++) {
      state.b[i] = Math.max(-3, Math.min(3, values[i] || 0));
      $("pc" + i).value = String(state.b[i]);
      $("pc" + i + "-value").textContent = state.b[i].toFixed(2);
    }
    update(true);
  }

  const AXES = ["x", "y", "z"];
  function buildPoseControls() {
    const presets = $("presets");
    for (const name of Object.keys(DATA.presets)) {
      const b = el("button", { type: "button", "data-preset": name }, name);
      b.addEventListener("click", () => setPreset(name));
      presets.appendChild(b);
    }
    const select = $("joint-select");
    DATA.joint_names.forEach((n, j) => select.appendChild(el("option", { value: String(j) }, n)));
    select.addEventListener("change", buildJointSliders);
    buildJointSliders();
  }

  function buildJointSliders() {
    const j = parseInt($("joint-select").value || "0", 10);
    const box = $("joint-sliders");
    box.textContent = "";
    for (let a = 0; a < 3; a++) {
      const lo = LIMITS[6 * j + 2 * a], hi = LIMITS[6 * j + 2 * a + 1];
      const row = el("div", { class: "slider" });
      row.appendChild(el("label", { for: "joint-" + AXES[a] }, "about local " + AXES[a]));
      const deg = (r) => (180 * r / Math.PI);
      const input = el("input", { type: "range", id: "joint-" + AXES[a], min: deg(lo).toFixed(1), max: deg(hi).toFixed(1), step: "0.5", value: deg(state.pose[3 * j + a]).toFixed(1) });
      const out = el("output", {}, deg(state.pose[3 * j + a]).toFixed(1) + "\u00b0");
      if (lo === 0 && hi === 0) { input.disabled = true; out.textContent = "locked"; }
      input.addEventListener("input", () => {
        state.pose[3 * j + a] = parseFloat(input.value) * Math.PI / 180;
        out.textContent = parseFloat(input.value).toFixed(1) + "\u00b0";
        update(false);
      });
      row.appendChild(input); row.appendChild(out);
      box.appendChild(row);
    }
  }

  function setPreset(name) {
    const p = DATA.presets[name];
    if (!p) throw new Error("no pose preset " + name);
    for (let i = 0; i < 3 * J; i++) state.pose[i] = p[i];
    document.querySelectorAll("#presets button").forEach((b) => b.classList.toggle("active", b.dataset.preset === name));
    buildJointSliders();
    update(false);
  }

  function gaussian() {
    let u = 0, v = 0;
    while (u === 0) u = Math.random();
    while (v === 0) v = Math.random();
    return Math.sqrt(-2 * Math.log(u)) * Math.cos(2 * Math.PI * v);
  }

  function bindControls() {
    $("reset-shape").addEventListener("click", () => setShape([]));
    $("random-shape").addEventListener("click", () => setShape(Array.from({ length: T }, gaussian)));
    for (const [id, key] of [["show-skeleton", "showSkeleton"], ["show-landmarks", "showLandmarks"], ["show-mesh", "showMesh"]]) {
      const box = $(id);
      box.checked = state[key];
      box.addEventListener("change", () => { state[key] = box.checked; requestDraw(); });
    }
    let drag = null;
    canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; canvas.setPointerCapture(e.pointerId); });
    canvas.addEventListener("pointerup", () => { drag = null; });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) { state.pan[0] -= dx * state.distance / 900; state.pan[1] += dy * state.distance / 900; }
      else { state.yaw -= dx * 0.01; state.pitch = Math.max(-1.4, Math.min(1.4, state.pitch + dy * 0.01)); }
      requestDraw();
    });
    canvas.addEventListener("contextmenu", (e) => e.preventDefault());
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.distance = Math.max(0.4, Math.min(12, state.distance * Math.exp(e.deltaY * 0.001))); requestDraw(); }, { passive: false });
    for (const [id, yaw] of [["view-front", 0], ["view-side", Math.PI / 2], ["view-back", Math.PI]]) {
      $(id).addEventListener("click", () => { state.yaw = yaw; state.pitch = 0.12; state.pan = [0, 0]; requestDraw(); });
    }
    window.addEventListener("resize", requestDraw);
  }

  // ------------------------------------------------------------------ start
  $("model-name").textContent = DATA.name + " " + DATA.asset_version;
  $("model-info").textContent = K + " vertices, " + DATA.n_faces + " faces, " + T + " shape components, " + J + " joints, " +
    LM_NAMES.length + " landmarks" + (DATA.license ? " \u00b7 " + DATA.license : "");
  if (DATA.description) $("model-description").textContent = DATA.description;
  buildShapeSliders();
  buildPoseControls();
  bindControls();
  update(true);
  {
    const s = state.measures.stature;
    state.target = [0, 0, 0.5 * s];
    state.distance = 1.9 * s + 0.4;
  }
  setPreset("scan posture");
  $("status").textContent = "";

  // A small API for scripts and tests: window.statbody.
  window.statbody = {
    ready: true,
    setShape: setShape,
    setPreset: setPreset,
    presets: () => Object.keys(DATA.presets),
    setPose: (values) => { for (let i = 0; i < 3 * J; i++) state.pose[i] = values[i] || 0; buildJointSliders(); update(false); },
    restVertices: () => Array.from(state.rest),
    posedVertices: () => Array.from(state.posed.vertices),
    posedJoints: () => Array.from(state.posed.joints),
    measurements: () => Object.assign({}, state.measures),
    frames: () => frames,
  };
})();
