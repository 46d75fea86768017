// The display surface evaluated in the browser from the streamed lattice (viser 1.1.1, pinned).
//
// Sent by app/viewer/surface_stream.py with the texture keeper (one RunJavascriptMessage per
// client, again whenever the display program changes). The Python side appends "(CONFIG);",
// so the file is ONE function expression.
//
// Why: a frame of the 64 x 64 display mesh is 48 KB of float32 vertices, the m x n lattice it
// is computed from 3 KB. The server streams the lattice (a hidden float32 point cloud whose
// last row carries the program key) and this evaluator computes what
// tissue/geometry/display_kernel.py computes on the server, in the same order:
//
//   S = Lu D Lv^T, S_u = dLu D Lv^T, S_v = Lu D dLv^T   (per coordinate; D the lattice)
//   N = normalize(S_u x S_v)                           (0 where the tangents are parallel)
//   V = S + b' N                                       b' = b, halved at the corners of every
//       triangle of V facing against the same triangle of S, up to `it` times, then 0
//
// and writes V into the surface mesh's position buffer (the mesh viser created with the
// topology's first vertices, found as the texture keeper finds it: window.__tissueTexture),
// then its normals and bounds (picking needs them).
//
// CONFIG = {mesh: surface mesh name, lattice: point-cloud name, key: program key (int),
//           m, n, ru, rv, it: fold iterations, Lu, Lv, dLu, dLv: base64 float64 row-major
//           (ru x m, rv x n), b: base64 float64 (ru*rv) or null (base surface off)}
//
// The beat played here (app/viewer/page_beat.py): E.beat(cfg) keeps a scene's data frames
// and playback factors and acknowledges them (a hidden button's click); E.play(cfg) a play.
// While the streamed lattice's last row is (key, play id, 0) with that play here, every
// animation frame draws X(t) = Lu D(t) Lv^T + e at the page's own clock, D(t) linear between
// the recorded frames around t * fps (looping), as tissue/playback.py computes it, and
// follows it with the server's low-pass (app/viewer/camera.py: Follower) moving the vertices
// by (root shift - own shift) instead of the root.
(function (cfg) {
  const w = window;
  let E = w.__tissueSurface;
  if (!E) {
    E = w.__tissueSurface = {
      programs: {}, // mesh name -> [program] (latest few keys)
      stats: {}, // mesh name -> {evaluations, lastMs, key, missing, errors, played, play}
      beats: {}, // mesh name -> [beat] (latest few keys)
      plays: {}, // mesh name -> {play id -> play} (latest few)
      acks: [], // button uuids to press once viser's sendMessage is there
      loop: false,
    };

    const bytesOf = (b64) => Uint8Array.from(atob(b64), (ch) => ch.charCodeAt(0)).buffer;
    const decodeF64 = (b64) => new Float64Array(bytesOf(b64));
    const decodeF32 = (b64) => new Float32Array(bytesOf(b64));
    const findPoints = (root) => {
      let found = null;
      root.traverse((o) => {
        if (found === null && o.isPoints) found = o;
      });
      return found;
    };

    // T[i][c][k] = sum_j L[c, j] D[i, j, k]: (m, rv, 3) from D (m*n rows of 3).
    const inner = (D, L, m, n, rv) => {
      const T = new Float64Array(m * rv * 3);
      for (let i = 0; i < m; i++) {
        for (let c = 0; c < rv; c++) {
          let x = 0, y = 0, z = 0;
          for (let j = 0; j < n; j++) {
            const l = L[c * n + j];
            const d = (i * n + j) * 3;
            x += l * D[d]; y += l * D[d + 1]; z += l * D[d + 2];
          }
          const t = (i * rv + c) * 3;
          T[t] = x; T[t + 1] = y; T[t + 2] = z;
        }
      }
      return T;
    };
    // out[a*rv + c][k] = sum_i L[a, i] T[i][c][k]
    const outer = (T, L, m, ru, rv) => {
      const out = new Float64Array(ru * rv * 3);
      for (let a = 0; a < ru; a++) {
        for (let i = 0; i < m; i++) {
          const l = L[a * m + i];
          if (l === 0) continue;
          const src = i * rv * 3;
          const dst = a * rv * 3;
          for (let q = 0; q < rv * 3; q++) out[dst + q] += l * T[src + q];
        }
      }
      return out;
    };
    const against = (g, s, i0, i1, i2) => {
      const a = 3 * i0, b = 3 * i1, c = 3 * i2;
      const gx1 = g[b] - g[a], gy1 = g[b + 1] - g[a + 1], gz1 = g[b + 2] - g[a + 2];
      const gx2 = g[c] - g[a], gy2 = g[c + 1] - g[a + 1], gz2 = g[c + 2] - g[a + 2];
      const sx1 = s[b] - s[a], sy1 = s[b + 1] - s[a + 1], sz1 = s[b + 2] - s[a + 2];
      const sx2 = s[c] - s[a], sy2 = s[c + 1] - s[a + 1], sz2 = s[c + 2] - s[a + 2];
      const gx = gy1 * gz2 - gz1 * gy2, gy = gz1 * gx2 - gx1 * gz2, gz = gx1 * gy2 - gy1 * gx2;
      const sx = sy1 * sz2 - sz1 * sy2, sy = sz1 * sx2 - sx1 * sz2, sz = sx1 * sy2 - sy1 * sx2;
      return gx * sx + gy * sy + gz * sz <= 0;
    };

    // The display vertices (ru*rv*3) for lattice rows D (m*n*3), program p.
    const evaluate = (p, D) => {
      const { m, n, ru, rv } = p;
      const T = inner(D, p.Lv, m, n, rv);
      const S = outer(T, p.Lu, m, ru, rv);
      if (p.b === null) return S;
      const Su = outer(T, p.dLu, m, ru, rv);
      const Sv = outer(inner(D, p.dLv, m, n, rv), p.Lu, m, ru, rv);
      const cnt = ru * rv;
      const N = new Float64Array(cnt * 3);
      for (let i = 0; i < cnt; i++) {
        const q = 3 * i;
        const x = Su[q + 1] * Sv[q + 2] - Su[q + 2] * Sv[q + 1];
        const y = Su[q + 2] * Sv[q] - Su[q] * Sv[q + 2];
        const z = Su[q] * Sv[q + 1] - Su[q + 1] * Sv[q];
        const len = Math.sqrt(x * x + y * y + z * z);
        if (len > 0) { N[q] = x / len; N[q + 1] = y / len; N[q + 2] = z / len; }
      }
      const off = Float64Array.from(p.b);
      const V = new Float64Array(cnt * 3);
      const marked = new Uint8Array(cnt);
      for (let it = 0; it <= p.it; it++) {
        for (let i = 0; i < cnt * 3; i++) V[i] = S[i] + off[(i / 3) | 0] * N[i];
        let folded = false;
        for (let a = 0; a < ru - 1; a++) {
          for (let c = 0; c < rv - 1; c++) {
            const i00 = a * rv + c, i10 = i00 + rv, i01 = i00 + 1, i11 = i10 + 1;
            if (against(V, S, i00, i10, i11)) {
              folded = true; marked[i00] = marked[i10] = marked[i11] = 1;
            }
            if (against(V, S, i00, i11, i01)) {
              folded = true; marked[i00] = marked[i11] = marked[i01] = 1;
            }
          }
        }
        if (!folded) return V;
        const factor = it < p.it - 1 ? 0.5 : 0.0;
        for (let i = 0; i < cnt; i++) {
          if (marked[i]) { off[i] *= factor; marked[i] = 0; }
        }
      }
      for (let i = 0; i < cnt * 3; i++) V[i] = S[i] + off[(i / 3) | 0] * N[i];
      return V;
    };

    // The played lattice rows (P*Q*3) of play pl, beat bt at the page's clock now; steps its
    // follow and sets pl.comp (the vertex shift that stands for it).
    // X(t) = Lu D(t) Lv^T of beat bt at playback time t (s): P*Q*3 rows.
    const beatAt = (bt, t) => {
      const nf = bt.F, sz = bt.m * bt.n * 3, fr = bt.frames;
      let pos = (t * bt.fps) % nf;
      if (pos < 0) pos += nf;
      const k = Math.floor(pos) % nf, a = pos - Math.floor(pos), k1 = (k + 1) % nf;
      const D = new Float64Array(sz);
      for (let i = 0; i < sz; i++) D[i] = (1 - a) * fr[k * sz + i] + a * fr[k1 * sz + i];
      return bt.Lu === null ? D : outer(inner(D, bt.Lv, bt.m, bt.n, bt.Q), bt.Lu, bt.m, bt.P, bt.Q);
    };
    const played = (vm, pl, bt) => {
      const now = performance.now();
      const X = beatAt(bt, pl.t + ((now - pl.recv) / 1000) * pl.speed);
      if (pl.offset !== null) for (let i = 0; i < X.length; i++) X[i] += pl.offset[i];
      pl.comp = [0, 0, 0];
      const f = pl.follow;
      if (f !== null) {
        const cnt = X.length / 3, c = [0, 0, 0];
        for (let i = 0; i < cnt; i++) for (let d = 0; d < 3; d++) c[d] += X[3 * i + d] / cnt;
        const dt = Math.max(0, (now - pl.last) / 1000);
        const alpha = 1 - Math.exp(-dt / f.tau);
        const root = vm.nodeRefFromName[f.root];
        for (let d = 0; d < 3; d++) {
          pl.shift[d] += alpha * (c[d] - f.ref[d] - pl.shift[d]);
          const rootShift = root ? -root.position.getComponent(d) : pl.shift[d];
          pl.comp[d] = rootShift - pl.shift[d];
        }
      }
      pl.last = now;
      return X;
    };

    // One mesh: evaluate when its lattice (or the geometry viser holds) changed, or every
    // animation frame while it plays the beat.
    const refresh = (vm, name, st) => {
      const progs = E.programs[name];
      const last = progs[progs.length - 1];
      const latRoot = vm.nodeRefFromName[last.lattice];
      const meshRoot = vm.nodeRefFromName[name];
      if (!latRoot || !meshRoot) return false;
      const keeper = w.__tissueTexture; // the texture keeper, always sent before a program
      if (!keeper || !keeper.findSurface) return false;
      const pts = findPoints(latRoot);
      const mesh = keeper.findSurface(meshRoot);
      if (pts === null || mesh === null) return false;
      const lat = pts.geometry && pts.geometry.attributes.position;
      const geom = mesh.geometry;
      const pos = geom && geom.attributes.position;
      if (!lat || !pos) return false;
      const D = lat.array;
      const playId = Math.round(D[D.length - 2]); // the last row: (program key, play id, 0)
      const pl = playId > 0 ? (E.plays[name] || {})[playId] : undefined;
      const bt = pl ? (E.beats[name] || []).find((b) => b.key === pl.beat) : undefined;
      st.play = bt ? playId : 0;
      if (!bt && lat.array === st.latArray && lat.version === st.latVersion && geom === st.geom &&
          pos.version === st.posVersion) return false;
      const key = Math.round(D[D.length - 3]);
      const p = progs.find((c) => c.key === key);
      st.latArray = lat.array; st.latVersion = lat.version; st.geom = geom;
      if (!p || D.length !== (p.m * p.n + 1) * 3 || pos.count !== p.ru * p.rv) {
        st.missing += 1; // program or topology not here yet: keep what is drawn
        st.posVersion = pos.version;
        return false;
      }
      const t0 = performance.now();
      const fromBeat = bt && bt.P * bt.Q === p.m * p.n;
      const V = evaluate(p, fromBeat ? played(vm, pl, bt) : D);
      if (fromBeat) {
        for (let i = 0; i < V.length; i++) V[i] += pl.comp[i % 3];
        st.played += 1;
      }
      pos.array.set(V);
      pos.needsUpdate = true;
      if (geom.attributes.normal) geom.computeVertexNormals();
      geom.computeBoundingSphere();
      if (geom.boundingBox !== null) geom.computeBoundingBox();
      st.posVersion = pos.version;
      st.evaluations += 1;
      st.lastMs = performance.now() - t0;
      st.key = key;
      return true;
    };

    const tick = () => {
      const vm = w.__viserMutable;
      if (vm && typeof vm.sendMessage === "function") {
        while (E.acks.length) { // "press" the beat's hidden button: this page plays it
          vm.sendMessage({ type: "GuiUpdateMessage", uuid: E.acks.shift(), updates: { value: true } });
        }
      }
      if (vm && vm.nodeRefFromName) {
        let drawn = false;
        for (const name of Object.keys(E.programs)) {
          try {
            if (refresh(vm, name, E.stats[name])) drawn = true;
          } catch (err) { // one bad frame must not stop the loop (the next one is drawn)
            E.stats[name].errors += 1;
          }
        }
        if (drawn && typeof vm.requestRender === "function") vm.requestRender();
      }
      requestAnimationFrame(tick);
    };

    E.evaluate = evaluate; // (program, lattice rows) -> vertices: the browser tests call it
    E.beatAt = (mesh, t) => { // the latest beat's rest lattice at playback time t (tests)
      const beats = E.beats[mesh] || [];
      return beats.length ? Array.from(beatAt(beats[beats.length - 1], t)) : null;
    };
    E.decode = decodeF64;

    E.register = (c) => {
      const progs = (E.programs[c.mesh] = E.programs[c.mesh] || []);
      if (progs.some((p) => p.key === c.key)) return;
      progs.push({
        key: c.key, lattice: c.lattice, m: c.m, n: c.n, ru: c.ru, rv: c.rv, it: c.it,
        Lu: decodeF64(c.Lu), Lv: decodeF64(c.Lv), dLu: decodeF64(c.dLu), dLv: decodeF64(c.dLv),
        b: c.b === null ? null : decodeF64(c.b),
      });
      progs.sort((a, b) => a.key - b.key);
      while (progs.length > 4) progs.shift();
      if (!E.stats[c.mesh]) {
        E.stats[c.mesh] = {
          evaluations: 0, lastMs: 0, key: -1, missing: 0, errors: 0, played: 0, play: 0,
          latArray: null, latVersion: -1, geom: null, posVersion: -1,
        };
      }
      E.stats[c.mesh].latArray = null; // re-evaluate with the new program
    };
    E.beat = (c) => {
      const beats = (E.beats[c.mesh] = E.beats[c.mesh] || []);
      if (!beats.some((b) => b.key === c.key)) {
        beats.push({
          key: c.key, F: c.F, m: c.m, n: c.n, P: c.P, Q: c.Q, fps: c.fps,
          frames: decodeF32(c.frames),
          Lu: c.Lu === null ? null : decodeF64(c.Lu), Lv: c.Lv === null ? null : decodeF64(c.Lv),
        });
        beats.sort((a, b) => a.key - b.key);
        while (beats.length > 2) beats.shift();
      }
      E.acks.push(c.ack);
    };
    E.play = (c) => { // a new play, or the same id anchored again
      const plays = (E.plays[c.mesh] = E.plays[c.mesh] || {});
      const now = performance.now();
      const old = plays[c.id]; // anchored again: its own follow goes on (it is the smoother)
      const keep = old && old.follow !== null && c.follow !== null;
      plays[c.id] = {
        beat: c.beat, t: c.t, speed: c.speed, recv: now, last: keep ? old.last : now,
        offset: c.offset === null ? null : decodeF32(c.offset), follow: c.follow,
        shift: keep ? old.shift : c.follow ? c.follow.shift.slice() : [0, 0, 0], comp: [0, 0, 0],
      };
      const ids = Object.keys(plays).map(Number).sort((a, b) => a - b);
      while (ids.length > 4) delete plays[ids.shift()];
    };
    if (!E.loop) {
      E.loop = true;
      requestAnimationFrame(tick);
    }
  }
  if (cfg) E.register(cfg);
})
