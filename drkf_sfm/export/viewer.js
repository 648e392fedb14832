// drkf-sfm report.html: a small self-contained 3D viewer (canvas 2D, no WebGL, no library).
// Orthographic orbit view of the sparse points (z-buffered, photo colours) with the camera
// centres, EXIF GPS positions and the residual between them drawn on top.
// Drag: orbit; shift-drag or right-drag: pan; wheel: zoom; double-click: reset.
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("viewer-data").textContent);
  var canvas = document.getElementById("viewer");
  var ctx = canvas.getContext("2d");
  var P = data.points, C = data.colors, N = P.length / 3;
  var cams = data.cameras, gps = data.gps;
  var showGps = document.getElementById("viewer-gps");
  var sizeSel = document.getElementById("viewer-size");

  // Centre and radius of everything drawn, so the first view frames the whole survey.
  var all = P.slice();
  cams.forEach(function (c) { all.push(c[0], c[1], c[2]); });
  var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (var i = 0; i < all.length; i += 3) {
    for (var k = 0; k < 3; k++) {
      lo[k] = Math.min(lo[k], all[i + k]); hi[k] = Math.max(hi[k], all[i + k]);
    }
  }
  if (!isFinite(lo[0])) { lo = [-1, -1, -1]; hi = [1, 1, 1]; }
  var ctr = [0, 1, 2].map(function (k) { return (lo[k] + hi[k]) / 2; });
  var radius = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1e-6) / 2;
  var view;
  function reset(pitch) {
    view = {yaw: 0, pitch: pitch, zoom: 0.9, panX: 0, panY: 0};
  }
  reset(0.9);

  // pitch 0: top view (screen right = east, up = north); pitch pi/2: side view from the south.
  function project(x, y, z, out) {
    var cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
    var cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
    x -= ctr[0]; y -= ctr[1]; z -= ctr[2];
    var X = cy * x - sy * y, Y = sy * x + cy * y;
    var s = view.zoom * Math.min(canvas.width, canvas.height) / (2 * radius);
    out[0] = canvas.width / 2 + X * s + view.panX;
    out[1] = canvas.height / 2 - (cp * Y + sp * z) * s + view.panY;
    out[2] = -sp * Y + cp * z;           // larger = nearer the viewer
    return s;
  }

  function draw() {
    var dpr = window.devicePixelRatio || 1;
    var w = Math.round(canvas.clientWidth * dpr), h = Math.round(canvas.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    var img = ctx.createImageData(w, h), buf = img.data;
    var depth = new Float32Array(w * h).fill(-Infinity);
    for (var j = 3; j < buf.length; j += 4) { buf[j - 3] = 250; buf[j - 2] = 250; buf[j - 1] = 250; buf[j] = 255; }
    var q = [0, 0, 0], r = Math.round(Number(sizeSel.value) * dpr), s = 1;
    for (var n = 0; n < N; n++) {
      s = project(P[3 * n], P[3 * n + 1], P[3 * n + 2], q);
      var px = Math.round(q[0]), py = Math.round(q[1]);
      if (px < 0 || py < 0 || px >= w || py >= h) continue;
      var col = C[n];
      for (var dy = 0; dy < r; dy++) {
        for (var dx = 0; dx < r; dx++) {
          var xx = px + dx, yy = py + dy;
          if (xx >= w || yy >= h) continue;
          var idx = yy * w + xx;
          if (q[2] <= depth[idx]) continue;
          depth[idx] = q[2];
          buf[4 * idx] = (col >> 16) & 255; buf[4 * idx + 1] = (col >> 8) & 255; buf[4 * idx + 2] = col & 255;
        }
      }
    }
    ctx.putImageData(img, 0, 0);
    var a = [0, 0, 0], b = [0, 0, 0];
    ctx.lineWidth = dpr;
    if (showGps.checked) {
      cams.forEach(function (c) {   // residual: camera centre to its GPS
        if (c[3] === null) return;
        project(c[0], c[1], c[2], a); project(c[3], c[4], c[5], b);
        ctx.strokeStyle = "rgba(214,39,40,0.9)";
        ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      });
      gps.forEach(function (g) {
        project(g[0], g[1], g[2], a);
        var d = 3 * dpr;
        ctx.strokeStyle = g[3] ? "rgb(214,39,40)" : "rgb(0,0,0)";
        ctx.beginPath(); ctx.moveTo(a[0] - d, a[1] - d); ctx.lineTo(a[0] + d, a[1] + d);
        ctx.moveTo(a[0] - d, a[1] + d); ctx.lineTo(a[0] + d, a[1] - d); ctx.stroke();
      });
    }
    cams.forEach(function (c) {
      project(c[0], c[1], c[2], a);
      // short line along the viewing direction, then the centre as a dot
      project(c[0] + c[6] * radius * 0.04, c[1] + c[7] * radius * 0.04, c[2] + c[8] * radius * 0.04, b);
      ctx.strokeStyle = "rgb(31,119,180)";
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      ctx.fillStyle = "rgb(31,119,180)";
      ctx.beginPath(); ctx.arc(a[0], a[1], 3.5 * dpr, 0, 2 * Math.PI); ctx.fill();
    });
    // scale bar: the largest power of ten (x1, 2, 5) shorter than a fifth of the canvas
    var unit = w / 5 / s, p10 = Math.pow(10, Math.floor(Math.log10(unit))), len = p10;
    [2, 5].forEach(function (f) { if (f * p10 <= unit) len = f * p10; });
    ctx.fillStyle = "rgb(0,0,0)";
    ctx.fillRect(12 * dpr, h - 14 * dpr, len * s, 3 * dpr);
    ctx.font = (12 * dpr) + "px sans-serif";
    ctx.fillText(len + " " + data.units, 12 * dpr, h - 20 * dpr);
  }

  var drag = null;
  canvas.addEventListener("pointerdown", function (e) {
    drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2};
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", function (e) {
    if (!drag) return;
    var dx = e.clientX - drag.x, dy = e.clientY - drag.y, dpr = window.devicePixelRatio || 1;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) { view.panX += dx * dpr; view.panY += dy * dpr; }
    else {
      view.yaw += dx * 0.01;
      view.pitch = Math.max(0, Math.min(Math.PI / 2, view.pitch + dy * 0.01));
    }
    requestAnimationFrame(draw);
  });
  canvas.addEventListener("pointerup", function () { drag = null; });
  canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault();
    view.zoom *= Math.exp(-e.deltaY * 0.0015);
    requestAnimationFrame(draw);
  }, {passive: false});
  canvas.addEventListener("dblclick", function () { reset(0.9); draw(); });
  document.getElementById("viewer-top").onclick = function () { reset(0); draw(); };
  document.getElementById("viewer-oblique").onclick = function () { reset(0.9); draw(); };
  document.getElementById("viewer-side").onclick = function () { reset(Math.PI / 2); draw(); };
  showGps.onchange = draw;
  sizeSel.onchange = draw;
  window.addEventListener("resize", draw);
  draw();
})();
