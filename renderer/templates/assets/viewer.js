/* flowreel 3D viewer: an orbit/scrub view of a clip's joints on comparison pages.
 *
 * Why our own small WebGL2 code and no library (three.js, regl, ...): the pages must open from
 * file:// with no network and no CDN, flowreel installs nothing from npm at set-up or run time, and
 * a figure of tapered capsules on a floor grid needs two meshes and one shader program. This one
 * dependency-free file (a few hundred lines) is copied next to the page with report.js/report.css.
 *
 * Data: the "3D" button of a cell names a script file (<page>.motion/<hash>.js, written by
 * renderer/report.py) that assigns window.FLOWREEL_MOTIONS[hash] = {fps, frames, joints, parents,
 * positions (flat integers in 0.1 cm, world frame, Y up), centre (follow target x, z per frame),
 * radius / joint_radius / head (cm), sides, colors}. It is loaded with a <script> element on first
 * open, because Chromium blocks fetch/XHR from file:// pages.
 *
 * Sync: the viewer shows its cell's video frame: frame n = floor(currentTime * fps) (as report.js
 * counts), i.e. motion time n / video fps, joints interpolated linearly between motion frames (as
 * the offline renderer resamples). Without a video the row's scrubber drives it.
 * Scale: every viewer of a row uses one camera distance and look-at height (fitted to the row's
 * tallest and widest clip: flowreel-data rows[i].view) and shares one orbit / zoom / style state,
 * so a child-sized retarget looks smaller than the adult. The floor is the plane y = 0 (a grid of
 * 50 cm tiles), never moved: a sunk or floating motion shows as such. The camera follows the clip's
 * smoothed centre horizontally, like the renderer's follow camera.
 * Errors (no WebGL2, a data file that does not load) are shown in the viewer and the row's status
 * line, never thrown.
 */
(function () {
  'use strict';

  window.FLOWREEL_MOTIONS = window.FLOWREEL_MOTIONS || {};

  var FOV = 35, AZ0 = 30, EL0 = 15, MARGIN = 1.12, TILE = 50;
  var BG = [0.93, 0.94, 0.96], FLOOR = [0.87, 0.88, 0.90], GRID = [0.70, 0.72, 0.76], SHADOW = [0.72, 0.735, 0.76];
  var LIGHT = dirOf(40, 60);

  // ---------------------------------------------------------------------------------------------
  // small math (column-major 4x4 matrices in Float32Array, as WebGL expects)

  function dirOf(azDeg, elDeg) {
    var a = azDeg * Math.PI / 180, e = elDeg * Math.PI / 180;
    return [Math.sin(a) * Math.cos(e), Math.sin(e), Math.cos(a) * Math.cos(e)];
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function len(a) { return Math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }
  function norm(a) { var l = len(a) || 1; return [a[0] / l, a[1] / l, a[2] / l]; }
  function mul(a, b) {
    var o = new Float32Array(16);
    for (var c = 0; c < 4; c++) {
      for (var r = 0; r < 4; r++) {
        o[c * 4 + r] = a[r] * b[c * 4] + a[4 + r] * b[c * 4 + 1] + a[8 + r] * b[c * 4 + 2] + a[12 + r] * b[c * 4 + 3];
      }
    }
    return o;
  }
  function perspective(fovDeg, aspect, near, far) {
    var f = 1 / Math.tan(fovDeg * Math.PI / 360), o = new Float32Array(16);
    o[0] = f / aspect; o[5] = f; o[10] = (far + near) / (near - far); o[11] = -1;
    o[14] = 2 * far * near / (near - far);
    return o;
  }
  function lookAt(eye, target) {
    var f = norm(sub(target, eye)), s = norm(cross(f, [0, 1, 0])), u = cross(s, f), o = new Float32Array(16);
    o[0] = s[0]; o[4] = s[1]; o[8] = s[2];
    o[1] = u[0]; o[5] = u[1]; o[9] = u[2];
    o[2] = -f[0]; o[6] = -f[1]; o[10] = -f[2];
    o[12] = -(s[0] * eye[0] + s[1] * eye[1] + s[2] * eye[2]);
    o[13] = -(u[0] * eye[0] + u[1] * eye[1] + u[2] * eye[2]);
    o[14] = f[0] * eye[0] + f[1] * eye[1] + f[2] * eye[2];
    o[15] = 1;
    return o;
  }
  var IDENTITY = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]);
  // Projection onto the floor y = 0 along the light: p -> p - L * p.y / L.y
  var SHADOW_M = new Float32Array([1, 0, 0, 0, -LIGHT[0] / LIGHT[1], 0, -LIGHT[2] / LIGHT[1], 0, 0, 0, 1, 0, 0, 0, 0, 1]);

  function rgb(hex) {
    var m = /^#([0-9a-f]{2})([0-9a-f]{2})([0-9a-f]{2})$/i.exec(hex || '');
    return m ? [parseInt(m[1], 16) / 255, parseInt(m[2], 16) / 255, parseInt(m[3], 16) / 255] : [0.27, 0.47, 0.67];
  }

  // ---------------------------------------------------------------------------------------------
  // GL program and meshes

  var VS = '#version 300 es\n' +
    'layout(location=0) in vec3 aPos;\nlayout(location=1) in vec3 aNrm;\n' +
    'uniform mat4 uVP, uModel, uShadow;\nuniform vec2 uRadius;\nuniform float uSphere;\n' +
    'out vec3 vN; out vec3 vW;\n' +
    'void main() {\n' +
    '  vec3 p = aPos; vec3 n = aNrm;\n' +
    '  if (uSphere > 0.5) { p = aPos * uRadius.x; }\n' +
    '  else { float r = mix(uRadius.x, uRadius.y, aPos.y); p = vec3(aPos.x * r, aPos.y, aPos.z * r); n = vec3(n.x, 0.0, n.z); }\n' +
    '  vec4 w = uShadow * (uModel * vec4(p, 1.0));\n' +
    '  vN = mat3(uModel) * n; vW = w.xyz;\n' +
    '  gl_Position = uVP * w;\n' +
    '}\n';
  var FS = '#version 300 es\nprecision highp float;\n' +
    'in vec3 vN; in vec3 vW;\n' +
    'uniform vec3 uColor, uLight, uEye, uBg;\nuniform vec2 uFog;\nuniform float uFlat;\n' +
    'out vec4 outColor;\n' +
    'void main() {\n' +
    '  vec3 c = uColor;\n' +
    '  if (uFlat < 0.5) {\n' +
    '    vec3 n = normalize(vN); vec3 v = normalize(uEye - vW);\n' +
    '    float d = max(dot(n, uLight), 0.0); float hemi = 0.5 + 0.5 * n.y;\n' +
    '    float rim = pow(1.0 - max(dot(n, v), 0.0), 3.0);\n' +
    '    c = uColor * (0.34 + 0.22 * hemi + 0.58 * d) + 0.10 * rim;\n' +
    '  }\n' +
    '  float f = smoothstep(uFog.x, uFog.y, distance(uEye, vW));\n' +
    '  outColor = vec4(mix(c, uBg, f), 1.0);\n' +
    '}\n';

  function compile(gl) {
    function sh(type, src) {
      var s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS) && !gl.isContextLost()) {
        throw new Error('shader: ' + gl.getShaderInfoLog(s));
      }
      return s;
    }
    var p = gl.createProgram();
    gl.attachShader(p, sh(gl.VERTEX_SHADER, VS));
    gl.attachShader(p, sh(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS) && !gl.isContextLost()) {
      throw new Error('program: ' + gl.getProgramInfoLog(p));
    }
    var u = {};
    ['uVP', 'uModel', 'uShadow', 'uRadius', 'uSphere', 'uColor', 'uLight', 'uEye', 'uBg', 'uFog', 'uFlat']
      .forEach(function (n) { u[n] = gl.getUniformLocation(p, n); });
    return {prog: p, u: u};
  }

  function mesh(gl, pos, nrm, idx, mode) {
    var vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    var b = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(pos), gl.STATIC_DRAW);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
    if (nrm) {
      var nb = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, nb);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(nrm), gl.STATIC_DRAW);
      gl.enableVertexAttribArray(1);
      gl.vertexAttribPointer(1, 3, gl.FLOAT, false, 0, 0);
    } else {
      gl.disableVertexAttribArray(1);
      gl.vertexAttrib3f(1, 0, 1, 0);
    }
    var ib = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, new Uint16Array(idx), gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    return {vao: vao, n: idx.length, mode: mode};
  }

  function cylinder(gl, seg) {  // radius 1, y from 0 to 1, open ends (joint spheres close them)
    var pos = [], nrm = [], idx = [];
    for (var i = 0; i <= seg; i++) {
      var a = 2 * Math.PI * i / seg, x = Math.cos(a), z = Math.sin(a);
      pos.push(x, 0, z, x, 1, z);
      nrm.push(x, 0, z, x, 0, z);
      if (i < seg) { var k = 2 * i; idx.push(k, k + 1, k + 2, k + 1, k + 3, k + 2); }
    }
    return mesh(gl, pos, nrm, idx, gl.TRIANGLES);
  }

  function sphere(gl, rings, seg) {
    var pos = [], idx = [];
    for (var r = 0; r <= rings; r++) {
      var th = Math.PI * r / rings;
      for (var s = 0; s <= seg; s++) {
        var ph = 2 * Math.PI * s / seg;
        pos.push(Math.sin(th) * Math.cos(ph), Math.cos(th), Math.sin(th) * Math.sin(ph));
        if (r < rings && s < seg) {
          var k = r * (seg + 1) + s;
          idx.push(k, k + seg + 1, k + 1, k + 1, k + seg + 1, k + seg + 2);
        }
      }
    }
    return mesh(gl, pos, pos, idx, gl.TRIANGLES);
  }

  // ---------------------------------------------------------------------------------------------
  // data files

  var pending = {};

  function loadMotion(src, key, done) {
    var M = window.FLOWREEL_MOTIONS;
    if (M[key]) { done(null, M[key]); return; }
    if (pending[key]) { pending[key].push(done); return; }
    pending[key] = [done];
    var s = document.createElement('script');
    s.src = src;
    s.async = true;
    function flush(err) {
      var cbs = pending[key] || [];
      delete pending[key];
      cbs.forEach(function (cb) { cb(err, err ? null : M[key]); });
    }
    s.onload = function () { flush(M[key] ? null : 'no motion data in ' + src); };
    s.onerror = function () { s.remove(); flush('could not load ' + src); };
    document.head.appendChild(s);
  }

  function prepare(d) {
    if (d._ready) { return d; }
    var unit = d.unit || 0.1, P = new Float32Array(d.positions.length), C = new Float32Array(d.centre.length);
    for (var i = 0; i < P.length; i++) { P[i] = d.positions[i] * unit; }
    for (var k = 0; k < C.length; k++) { C[k] = d.centre[k] * unit; }
    var lo = [Infinity, Infinity], hi = [-Infinity, -Infinity];
    for (var t = 0; t < d.frames; t++) {
      lo[0] = Math.min(lo[0], C[2 * t]); hi[0] = Math.max(hi[0], C[2 * t]);
      lo[1] = Math.min(lo[1], C[2 * t + 1]); hi[1] = Math.max(hi[1], C[2 * t + 1]);
    }
    d.P = P; d.C = C; d.lo = lo; d.hi = hi;
    d.rgb = {C: rgb(d.colors && d.colors.C), L: rgb(d.colors && d.colors.L), R: rgb(d.colors && d.colors.R)};
    d._ready = true;
    return d;
  }

  // ---------------------------------------------------------------------------------------------
  // per-row shared state (camera orbit, zoom, style) and data

  var pageData = (function () {
    var el = document.getElementById('flowreel-data');
    try { return el ? JSON.parse(el.textContent || '{}') : {}; } catch (e) { return {}; }
  }());
  var rowStates = [];

  function rowState(rowEl) {
    var i = parseInt(rowEl.getAttribute('data-row'), 10) || 0;
    if (!rowStates[i]) {
      var info = (pageData.rows || [])[i] || {};
      rowStates[i] = {az: AZ0, el: EL0, zoom: 1, style: 'body', view: info.view || null,
                      start: info.start || 0, viewers: []};
    }
    return rowStates[i];
  }

  function report(rowEl, msg) {
    var st = rowEl && rowEl.querySelector('.status');
    if (!st) { return; }
    var line = document.createElement('span');
    line.textContent = msg + ' ';
    st.appendChild(line);
  }

  // ---------------------------------------------------------------------------------------------
  // one viewer (one cell)

  function Viewer(button) {
    this.button = button;
    this.media = button.closest('.media');
    this.cell = button.closest('.cell');
    this.row = button.closest('.sync-row');
    this.state = rowState(this.row);
    this.video = this.media.querySelector('video');
    this.scrub = this.row.querySelector('input.scrub');
    this.vfps = this.video ? (parseFloat(this.video.getAttribute('data-fps')) || 30) : (parseFloat(this.row.getAttribute('data-fps')) || 30);
    this.data = null;
    this.gl = null;
    this.raf = 0;
    this.dirty = true;
    this.shown = -1;
    this.frame = -1;
    this.open();
  }

  Viewer.prototype.message = function (text) { if (this.msg) { this.msg.textContent = text; } };

  Viewer.prototype.open = function () {
    var self = this;
    this.box = document.createElement('div');
    this.box.className = 'viewer3d';
    this.canvas = document.createElement('canvas');
    this.canvas.setAttribute('aria-label', '3D view of the joints; drag to orbit, wheel to zoom, double-click to reset');
    this.msg = document.createElement('div');
    this.msg.className = 'vmsg';
    this.styleBtn = document.createElement('button');
    this.styleBtn.type = 'button';
    this.styleBtn.className = 'vstyle';
    this.styleBtn.title = 'mannequin (body) or stick figure';
    this.styleBtn.textContent = this.state.style === 'body' ? 'stick' : 'body';
    this.box.appendChild(this.canvas);
    this.box.appendChild(this.msg);
    this.box.appendChild(this.styleBtn);
    this.media.appendChild(this.box);
    this.media.classList.add('open3d');
    this.button.setAttribute('aria-pressed', 'true');
    this.button.textContent = 'video';
    this.state.viewers.push(this);
    this.message('loading\u2026');
    this.bind();
    loadMotion(this.button.getAttribute('data-motion-src'), this.button.getAttribute('data-motion-key'), function (err, d) {
      if (!self.box) { return; }  // closed meanwhile
      if (err) { self.message(err); report(self.row, '3D view: ' + err + '.'); return; }
      self.data = prepare(d);
      if (!self.initGL()) { return; }
      self.message('drag: orbit \u00b7 wheel: zoom \u00b7 double-click: reset');
      self.tick();
    });
  };

  Viewer.prototype.initGL = function () {
    var gl = this.canvas.getContext('webgl2', {antialias: true, alpha: false, depth: true, premultipliedAlpha: false});
    if (!gl) {
      this.message('The 3D view needs WebGL2, which this browser does not offer here.');
      report(this.row, '3D view: WebGL2 is not available in this browser.');
      return false;
    }
    this.gl = gl;
    try {
      this.prog = compile(gl);
      this.cyl = cylinder(gl, 18);
      this.sph = sphere(gl, 14, 22);
      this.buildFloor();
    } catch (e) {
      this.message('3D view failed: ' + e.message);
      report(this.row, '3D view failed: ' + e.message + '.');
      this.gl = null;
      return false;
    }
    return true;
  };

  Viewer.prototype.buildFloor = function () {
    var gl = this.gl, d = this.data, v = this.state.view || {}, R = (v.reach || 100) + (v.pad || 30);
    var ext = Math.max(600, 8 * R);
    var x0 = Math.floor((d.lo[0] - ext) / TILE) * TILE, x1 = Math.ceil((d.hi[0] + ext) / TILE) * TILE;
    var z0 = Math.floor((d.lo[1] - ext) / TILE) * TILE, z1 = Math.ceil((d.hi[1] + ext) / TILE) * TILE;
    // lines cut into tile-long segments: a long line crossing the plane of the eye is clipped badly
    // by some GL implementations (seen with SwiftShader: whole lines went missing)
    var lines = [], idx = [], n = 0, x, z;
    for (x = x0; x <= x1; x += TILE) {
      for (z = z0; z < z1; z += TILE) { lines.push(x, 0, z, x, 0, z + TILE); idx.push(n, n + 1); n += 2; }
    }
    for (z = z0; z <= z1; z += TILE) {
      for (x = x0; x < x1; x += TILE) { lines.push(x, 0, z, x + TILE, 0, z); idx.push(n, n + 1); n += 2; }
    }
    this.grid = mesh(gl, lines, null, idx, gl.LINES);
    var F = 4 * ext;
    this.floor = mesh(gl, [x0 - F, 0, z0 - F, x1 + F, 0, z0 - F, x1 + F, 0, z1 + F, x0 - F, 0, z1 + F], null,
                      [0, 2, 1, 0, 3, 2], gl.TRIANGLES);
  };

  Viewer.prototype.bind = function () {
    var self = this, st = this.state, drag = null;
    this.onDown = function (e) {
      if (e.button !== 0) { return; }
      drag = {x: e.clientX, y: e.clientY, id: e.pointerId};
      try { self.canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic events */ }
      e.preventDefault();
    };
    this.onMove = function (e) {
      if (!drag || e.pointerId !== drag.id) { return; }
      st.az -= (e.clientX - drag.x) * 0.4;
      st.el = Math.max(2, Math.min(85, st.el + (e.clientY - drag.y) * 0.3));
      drag.x = e.clientX; drag.y = e.clientY;
      rowDirty(st);
    };
    this.onUp = function (e) { if (drag && e.pointerId === drag.id) { drag = null; } };
    this.onWheel = function (e) {
      e.preventDefault();
      var dy = e.deltaMode === 1 ? e.deltaY * 16 : e.deltaY;
      st.zoom = Math.max(0.2, Math.min(5, st.zoom * Math.exp(dy * 0.0015)));
      rowDirty(st);
    };
    this.onDbl = function () { st.az = AZ0; st.el = EL0; st.zoom = 1; rowDirty(st); };
    this.onStyle = function () {
      st.style = st.style === 'body' ? 'stick' : 'body';
      st.viewers.forEach(function (w) { w.styleBtn.textContent = st.style === 'body' ? 'stick' : 'body'; });
      rowDirty(st);
    };
    this.onLost = function (e) { e.preventDefault(); self.message('3D view: the WebGL context was lost; reopen the view.'); };
    this.canvas.addEventListener('pointerdown', this.onDown);
    this.canvas.addEventListener('pointermove', this.onMove);
    this.canvas.addEventListener('pointerup', this.onUp);
    this.canvas.addEventListener('pointercancel', this.onUp);
    this.canvas.addEventListener('wheel', this.onWheel, {passive: false});
    this.canvas.addEventListener('dblclick', this.onDbl);
    this.canvas.addEventListener('webglcontextlost', this.onLost);
    this.styleBtn.addEventListener('click', this.onStyle);
  };

  function rowDirty(st) { st.viewers.forEach(function (w) { w.dirty = true; }); }

  Viewer.prototype.close = function () {
    if (this.raf) { cancelAnimationFrame(this.raf); this.raf = 0; }
    var i = this.state.viewers.indexOf(this);
    if (i >= 0) { this.state.viewers.splice(i, 1); }
    if (this.gl) {
      var ext = this.gl.getExtension('WEBGL_lose_context');
      if (ext) { ext.loseContext(); }  // free the context now: browsers keep only ~16
      this.gl = null;
    }
    if (this.box) { this.box.remove(); this.box = null; }
    this.media.classList.remove('open3d');
    this.button.setAttribute('aria-pressed', 'false');
    this.button.textContent = '3D';
  };

  /* The video frame the cell shows now (as report.js counts: floor(t * fps)). */
  Viewer.prototype.videoFrame = function () {
    var v = this.video;
    if (v && v.readyState >= 1) {
      var n = parseInt(v.getAttribute('data-frames'), 10) || Infinity;
      return Math.max(0, Math.min(n - 1, Math.floor(v.currentTime * this.vfps + 1e-4)));
    }
    if (!v && this.scrub) { return parseInt(this.scrub.value, 10) || 0; }
    return this.state.start || 0;
  };

  Viewer.prototype.tick = function () {
    var self = this;
    if (!this.box) { return; }
    var f = this.videoFrame();
    var w = Math.max(1, Math.round(this.canvas.clientWidth * (window.devicePixelRatio || 1)));
    var h = Math.max(1, Math.round(this.canvas.clientHeight * (window.devicePixelRatio || 1)));
    if (w !== this.canvas.width || h !== this.canvas.height) { this.canvas.width = w; this.canvas.height = h; this.dirty = true; }
    if (this.gl && (f !== this.shown || this.dirty)) {
      this.draw(f);
      this.shown = f;
      this.dirty = false;
    }
    this.raf = requestAnimationFrame(function () { self.tick(); });
  };

  /* Joint positions at motion time t (s), linear between frames; and the follow target (x, z). */
  Viewer.prototype.pose = function (t) {
    var d = this.data, J = d.joints, m = Math.max(0, Math.min(d.frames - 1, t * d.fps));
    var i0 = Math.floor(m), i1 = Math.min(d.frames - 1, i0 + 1), a = m - i0, out = new Float32Array(3 * J);
    for (var k = 0; k < 3 * J; k++) { out[k] = d.P[i0 * 3 * J + k] * (1 - a) + d.P[i1 * 3 * J + k] * a; }
    var c = [d.C[2 * i0] * (1 - a) + d.C[2 * i1] * a, d.C[2 * i0 + 1] * (1 - a) + d.C[2 * i1 + 1] * a];
    return {p: out, c: c, frame: m};
  };

  Viewer.prototype.camera = function (centre) {
    var st = this.state, v = st.view || {y_lo: 0, y_hi: this.data.height, reach: 50, pad: 0.16 * this.data.height};
    var aspect = this.canvas.width / this.canvas.height;
    var ty = 0.5 * (v.y_lo + v.y_hi), hv = Math.max(ty - v.y_lo, v.y_hi + v.pad - ty), R = v.reach + v.pad;
    var tY = Math.tan(FOV * Math.PI / 360) / MARGIN, tX = tY * aspect;
    var dist = (Math.max(hv / tY, R / tX) + R) * st.zoom;
    var target = [centre[0], ty, centre[1]], back = dirOf(st.az, st.el);
    var eye = [target[0] + back[0] * dist, target[1] + back[1] * dist, target[2] + back[2] * dist];
    var proj = perspective(FOV, aspect, Math.max(1, dist * 0.02), dist * 60 + 1e4);
    return {vp: mul(proj, lookAt(eye, target)), eye: eye, dist: dist};
  };

  Viewer.prototype.draw = function (videoFrame) {
    var gl = this.gl, d = this.data, P = this.prog, u = P.u;
    if (!gl || gl.isContextLost()) { return; }
    var pose = this.pose(videoFrame / this.vfps), cam = this.camera(pose.c), st = this.state;
    this.frame = pose.frame;
    this.canvas.setAttribute('data-video-frame', String(videoFrame));
    this.canvas.setAttribute('data-motion-frame', pose.frame.toFixed(3));
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(BG[0], BG[1], BG[2], 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(P.prog);
    gl.uniformMatrix4fv(u.uVP, false, cam.vp);
    gl.uniform3fv(u.uLight, LIGHT);
    gl.uniform3fv(u.uEye, cam.eye);
    gl.uniform3fv(u.uBg, BG);
    gl.uniform2f(u.uFog, 1.3 * cam.dist, 4.5 * cam.dist);
    gl.enable(gl.DEPTH_TEST);
    gl.disable(gl.CULL_FACE);

    // floor (pushed back a little so the grid and the shadow on y = 0 pass the depth test)
    gl.uniformMatrix4fv(u.uModel, false, IDENTITY);
    gl.uniformMatrix4fv(u.uShadow, false, IDENTITY);
    gl.uniform1f(u.uSphere, 1); gl.uniform2f(u.uRadius, 1, 1); gl.uniform1f(u.uFlat, 1);
    gl.uniform3fv(u.uColor, FLOOR);
    gl.enable(gl.POLYGON_OFFSET_FILL);
    gl.polygonOffset(2, 2);
    gl.depthFunc(gl.LESS);
    gl.depthMask(true);
    this.drawMesh(this.floor);
    gl.disable(gl.POLYGON_OFFSET_FILL);
    gl.depthFunc(gl.LEQUAL);
    gl.depthMask(false);
    // shadow: the figure flattened onto the floor along the light
    gl.uniformMatrix4fv(u.uShadow, false, SHADOW_M);
    gl.uniform3fv(u.uColor, SHADOW);
    this.drawFigure(pose.p, st.style, true);
    gl.uniformMatrix4fv(u.uShadow, false, IDENTITY);
    gl.uniformMatrix4fv(u.uModel, false, IDENTITY);
    gl.uniform1f(u.uSphere, 1); gl.uniform2f(u.uRadius, 1, 1);
    gl.uniform3fv(u.uColor, GRID);
    this.drawMesh(this.grid);
    // the figure
    gl.depthMask(true);
    gl.depthFunc(gl.LESS);
    gl.uniform1f(u.uFlat, 0);
    this.drawFigure(pose.p, st.style, false);
  };

  Viewer.prototype.drawMesh = function (m) {
    var gl = this.gl;
    gl.bindVertexArray(m.vao);
    gl.drawElements(m.mode, m.n, gl.UNSIGNED_SHORT, 0);
    gl.bindVertexArray(null);
  };

  Viewer.prototype.drawFigure = function (p, style, shadow) {
    var gl = this.gl, u = this.prog.u, d = this.data, J = d.joints, H = d.height || 170;
    var stick = style === 'stick', model = new Float32Array(16), j, k;
    function at(i) { return [p[3 * i], p[3 * i + 1], p[3 * i + 2]]; }
    function color(i) { if (!shadow) { gl.uniform3fv(u.uColor, d.rgb[d.sides.charAt(i)] || d.rgb.C); } }
    // bones: tapered cylinders parent -> child
    gl.uniform1f(u.uSphere, 0);
    for (j = 0; j < J; j++) {
      var pa = d.parents[j];
      var r = stick ? (d.radius[j] > 0 ? 0.011 * H : 0) : d.radius[j];
      if (pa < 0 || !(r > 0)) { continue; }
      var a = at(pa), b = at(j), ax = sub(b, a), L = len(ax);
      if (L < 1e-3) { continue; }
      var y = [ax[0] / L, ax[1] / L, ax[2] / L];
      var ref = Math.abs(y[1]) < 0.9 ? [0, 1, 0] : [1, 0, 0];
      var x = norm(cross(ref, y)), z = cross(x, y);
      model[0] = x[0]; model[1] = x[1]; model[2] = x[2]; model[3] = 0;
      model[4] = ax[0]; model[5] = ax[1]; model[6] = ax[2]; model[7] = 0;
      model[8] = z[0]; model[9] = z[1]; model[10] = z[2]; model[11] = 0;
      model[12] = a[0]; model[13] = a[1]; model[14] = a[2]; model[15] = 1;
      gl.uniformMatrix4fv(u.uModel, false, model);
      gl.uniform2f(u.uRadius, stick ? r : r * 1.03, stick ? r : r * 0.93);
      color(j);
      this.drawMesh(this.cyl);
    }
    // joints: spheres (and the mannequin's head)
    gl.uniform1f(u.uSphere, 1);
    model.set(IDENTITY);
    for (j = 0; j < J; j++) {
      var rj = stick ? (d.joint_radius[j] > 0 || (d.head && d.head[0] === j) ? 0.018 * H : 0) : d.joint_radius[j];
      var pj = at(j);
      if (!stick && d.head && d.head[0] === j) {  // head: a ball above the head joint, along neck -> head
        var up = norm(sub(pj, at(d.parents[j])));
        for (k = 0; k < 3; k++) { pj[k] += up[k] * d.head[2]; }
        rj = d.head[1];
      }
      if (!(rj > 0)) { continue; }
      model[12] = pj[0]; model[13] = pj[1]; model[14] = pj[2];
      gl.uniformMatrix4fv(u.uModel, false, model);
      gl.uniform2f(u.uRadius, rj, rj);
      color(j);
      this.drawMesh(this.sph);
    }
  };

  // ---------------------------------------------------------------------------------------------

  var viewers = new Map();

  function toggle(button) {
    var v = viewers.get(button);
    if (v) { v.close(); viewers.delete(button); return; }
    viewers.set(button, new Viewer(button));
  }

  function init() {
    Array.prototype.forEach.call(document.querySelectorAll('button.view3d'), function (b) {
      b.addEventListener('click', function (e) { e.stopPropagation(); toggle(b); });
    });
    /* For tests and the console: the open viewers and their state. */
    window.flowreelViewers = {
      open: function () { return Array.from(viewers.values()); },
      toggle: toggle,
      state: function () {
        return Array.from(viewers.values()).map(function (v) {
          return {row: parseInt(v.row.getAttribute('data-row'), 10), ready: !!(v.gl && v.shown >= 0),
                  videoFrame: v.shown, motionFrame: v.frame, style: v.state.style, az: v.state.az,
                  el: v.state.el, zoom: v.state.zoom};
        });
      }
    };
  }

  if (document.readyState === 'loading') { document.addEventListener('DOMContentLoaded', init); } else { init(); }
}());
