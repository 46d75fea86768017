// Texture attachment for the streamed tissue mesh (viser 1.1.1, pinned).
//
// Sent by app/viewer/mesh.py through viser's private RunJavascriptMessage, once per
// client (on connect) and again on every topology change. The Python side
// appends "(CONFIG);" to this file, so the file is ONE function expression.
//
// Why: viser's add_mesh_simple streams positions in place (cheap) but has no
// UVs and no texture. The texture travels once inside a hidden carrier GLB
// (GLTFLoader decodes it into a THREE.Texture, flipY = false, sRGB); the UVs
// travel in CONFIG (base64 float32, already flipped to glTF's convention).
// This keeper attaches both to the simple mesh's THREE objects, found through
// window.__viserMutable.nodeRefFromName (the client's own e2e-test hook), and
// re-attaches whenever viser re-creates the mesh, the material or the
// geometry (new client, same-name re-add, vertex-count change).
//
// CONFIG = {mesh: scene name of the simple mesh, tex: scene name of the
//           hidden carrier GLB, uv: base64 of (V, 2) float32, count: V,
//           key: topology id (int, increasing)}
// Re-sending the same CONFIG is harmless (idempotent).
//
// First seconds: the server adds the mesh fully transparent (opacity 0), so a page
// never shows it untextured (the white "ghost" of headless software WebGL, where the
// carrier's texture is decoded seconds after the mesh arrives). show() makes it opaque
// in the same synchronous step that attaches the texture and UVs, and hide() makes it
// transparent again whenever they are missing (a topology change in flight).
(function (cfg) {
  const w = window;
  let K = w.__tissueTexture;
  if (!K) {
    K = w.__tissueTexture = {
      entries: {}, // mesh name -> [{cfg, uv, uvAttr}] (latest few topologies)
      stats: {}, // mesh name -> {renders, untexturedRenders, updates, attached, key, ...}
      loop: false,
    };

    const decodeF32 = (b64) => {
      const bin = atob(b64);
      const bytes = new Uint8Array(bin.length);
      for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
      return new Float32Array(bytes.buffer);
    };

    // The simple mesh: BasicMesh renders <group><mesh standard material/>...
    // (a ShadowMesh sibling uses ShadowMaterial, outlines use a ShaderMaterial).
    const findSurface = (root) => {
      let found = null;
      root.traverse((o) => {
        if (found === null && o.isMesh && o.material && o.material.isMeshStandardMaterial) {
          found = o;
        }
      });
      return found;
    };
    K.findSurface = findSurface; // the surface evaluator (viewer_surface.js) finds it so too
    const findTexture = (root) => {
      let found = null;
      root.traverse((o) => {
        if (found === null && o.isMesh && o.material && o.material.map) found = o.material.map;
      });
      return found;
    };

    // Make `mesh` textured with the UV set registered for its vertex count.
    // Several UV sets per mesh name are kept (the latest few topologies), so
    // it does not matter whether a topology change's new mesh or its new UVs
    // reach this client first. Returns true when something changed.
    // material.visible = false also keeps three.js from compiling the untextured
    // shader at all (in software WebGL a program costs up to a second): the first
    // program built is the textured one.
    const show = (mat) => {
      if (mat.opacity !== 1 || mat.transparent || !mat.visible) {
        mat.opacity = 1;
        mat.transparent = false;
        mat.visible = true;
        mat.needsUpdate = true;
        return true;
      }
      return false;
    };
    const hide = (mat) => {
      if (mat.opacity !== 0 || mat.visible) {
        mat.opacity = 0;
        mat.transparent = true;
        mat.visible = false;
        mat.needsUpdate = true;
        return true;
      }
      return false;
    };

    const ensure = (name, mesh) => {
      const sets = K.entries[name];
      const vm = w.__viserMutable;
      if (!sets || !vm || !vm.nodeRefFromName) return false;
      const geom = mesh.geometry;
      const mat = mesh.material;
      const pos = geom && geom.attributes.position;
      if (!pos || !mat) return false;
      const st = K.stats[name];
      let e = null;
      for (const cand of sets) if (cand.cfg.count === pos.count) e = cand; // latest wins
      let changed = false;
      if (e === null) {
        // UVs for this vertex count not here yet. A stale UV attribute of the
        // wrong length would make the draw fail: drop it and show the mesh
        // untextured for these frames instead.
        const uv = geom.attributes.uv;
        if (uv && uv.count !== pos.count) {
          geom.deleteAttribute("uv");
          mat.map = null;
          mat.needsUpdate = true;
          changed = true;
        }
        if (hide(mat)) changed = true;
        if (st) st.attached = false;
        return changed;
      }
      const texRoot = vm.nodeRefFromName[e.cfg.tex];
      const tex = texRoot ? findTexture(texRoot) : null;
      if (e.uvAttr === null) e.uvAttr = new pos.constructor(e.uv, 2);
      if (geom.attributes.uv !== e.uvAttr) {
        geom.setAttribute("uv", e.uvAttr);
        changed = true;
      }
      if (tex !== null && mat.map !== tex) {
        mat.map = tex;
        // White base colour: the texture is shown as is (lit, not tinted).
        if (mat.color) mat.color.setRGB(1, 1, 1);
        mat.needsUpdate = true;
        changed = true;
      }
      const attached = tex !== null && mat.map === tex && geom.attributes.uv === e.uvAttr;
      if (attached ? show(mat) : hide(mat)) changed = true;
      if (st) {
        if (attached && !st.attached && st.firstTextured < 0) st.firstTextured = performance.now();
        st.attached = attached;
        st.key = e.cfg.key;
      }
      return changed;
    };

    const hook = (name, mesh) => {
      if (mesh.__tissueHooked === name) return;
      mesh.__tissueHooked = name;
      const prev = mesh.onBeforeRender;
      // Runs right before this mesh is drawn: re-attach synchronously (no
      // frame drawn without the texture once it is available) and count
      // position-buffer versions, i.e. streamed updates actually drawn.
      mesh.onBeforeRender = function (...args) {
        ensure(name, this);
        const st = K.stats[name];
        if (st) {
          st.renders += 1;
          if (!st.attached && this.material.opacity > 0) st.untexturedRenders += 1;
          const v = this.geometry.attributes.position.version;
          if (v !== st.lastVersion) {
            st.lastVersion = v;
            st.updates += 1;
            st.updateTimes.push(performance.now());
            if (st.updateTimes.length > 600) st.updateTimes.shift();
          }
        }
        if (typeof prev === "function") prev.apply(this, args);
      };
    };

    const tick = () => {
      const vm = w.__viserMutable;
      if (vm && vm.nodeRefFromName) {
        for (const name of Object.keys(K.entries)) {
          const root = vm.nodeRefFromName[name];
          if (!root) continue;
          const mesh = findSurface(root);
          if (mesh === null) continue;
          hook(name, mesh);
          if (ensure(name, mesh) && typeof vm.requestRender === "function") vm.requestRender();
        }
      }
      requestAnimationFrame(tick);
    };

    K.register = (c) => {
      const sets = (K.entries[c.mesh] = K.entries[c.mesh] || []);
      if (sets.some((e) => e.cfg.key === c.key && e.cfg.count === c.count)) return;
      sets.push({ cfg: c, uv: decodeF32(c.uv), uvAttr: null });
      sets.sort((a, b) => a.cfg.key - b.cfg.key);
      while (sets.length > 4) sets.shift();
      if (!K.stats[c.mesh]) {
        K.stats[c.mesh] = {
          renders: 0, untexturedRenders: 0, updates: 0, lastVersion: -1, updateTimes: [],
          attached: false, key: -1, firstTextured: -1, // performance.now() of the first attach
        };
      }
    };
    if (!K.loop) {
      K.loop = true;
      requestAnimationFrame(tick);
    }

    // Not texture work, but this is the one script the viewer injects: viser 1.1.1's
    // Slider (client/src/components/Slider.tsx) sets its `dragging` state on mousedown,
    // disables its hint Tooltip while it is set (`hintDisabled={dragging}`), and clears
    // it only on a window "mouseup" (or Mantine's onChangeEnd). A press that ends without
    // a mouseup (pointercancel: the browser took the pointer, touch / pen; dragend: a
    // native drag-and-drop of selected text; a pointerup whose compatibility mouseup
    // never came) left it set: that slider's tooltip never showed again until the next
    // click anywhere. Such an ending gets a synthetic window mouseup (window listeners
    // only: viser's Slider and MultiSlider end their drag; Mantine's own listeners are on
    // the document and do not see it).
    let pendingUp = null;
    const endPress = () => {
      pendingUp = null;
      w.dispatchEvent(new MouseEvent("mouseup"));
    };
    w.addEventListener("mouseup", () => {
      if (pendingUp !== null) clearTimeout(pendingUp);
      pendingUp = null;
    }, true);
    w.addEventListener("pointerup", (e) => {
      if (e.pointerType === "mouse" && pendingUp === null) pendingUp = setTimeout(endPress, 0);
    }, true);
    w.addEventListener("pointercancel", endPress, true);
    w.addEventListener("dragend", endPress, true);

    // Not texture work either: viser 1.1.1's uPlot wrapper (uplot-react, resetScales
    // false) redraws a chart on new data without recalculating its axes (uPlot's
    // redraw(true, false)), so a chart whose axes came out empty (made while the page was
    // busy: seen under load in headless Chromium) kept no tick labels for good. Once a
    // second, a chart with data and a size and an axis without ticks gets its axes
    // recalculated (charts found through the client's own e2e hook, as the meshes are).
    setInterval(() => {
      const reg = (w.__viserTestpoints || {}).uplots || {};
      for (const { chart } of Object.values(reg)) {
        const x = chart && chart.data && chart.data[0];
        if (!x || x.length < 2 || !chart.bbox || chart.bbox.width <= 0) continue;
        if (chart.axes.some((a) => a.show !== false && !(a._values && a._values.length))) {
          chart.redraw(false, true);
        }
      }
    }, 1000);
  }
  if (cfg) K.register(cfg);
})
