/* Synchronised playback for flowreel comparison pages.
 *
 * Each <section class="sync-row"> has one set of controls driving all of its <video class="sync">.
 * The longest video leads; while playing, a follower whose time drifts from the leader's by more
 * than half a frame is seeked to the leader's time. Step buttons move exactly one frame (1/fps);
 * seeks land in the middle of a frame ((n + 0.5) / fps) so rounding of timestamps cannot show the
 * neighbouring frame. Errors are shown in the row's status line, never thrown.
 * A row starts at its posters' frame (data "start", the job's `poster_frame`): the videos are seeked
 * there once loaded and the counter reads it, numbered from 1 like the counter drawn in the videos.
 */
(function () {
  'use strict';

  function readData() {
    var el = document.getElementById('flowreel-data');
    if (!el) { return {}; }
    try { return JSON.parse(el.textContent || '{}'); } catch (e) { return {}; }
  }

  function SyncRow(root, info) {
    this.root = root;
    this.videos = Array.prototype.slice.call(root.querySelectorAll('video.sync'));
    info = info || {};
    this.fps = parseFloat(info.fps || root.dataset.fps) || 30;
    this.frames = parseInt(info.frames || root.dataset.frames, 10) || 0;
    this.leader = this.videos[0] || null;
    this.start = parseInt(info.start || root.dataset.start, 10) || 0;
    this.touched = false;  // no play, seek or step yet: the row shows its start frame
    this.playing = false;
    this.raf = 0;
    this.playBtn = root.querySelector('[data-act="play"]');
    this.scrub = root.querySelector('input.scrub');
    this.timeEl = root.querySelector('.time');
    this.speedEl = root.querySelector('select.speed');
    this.loopEl = root.querySelector('input.loop');
    this.statusEl = root.querySelector('.status');
    this.bind();
    this.render();
  }

  SyncRow.prototype.report = function (msg) {
    if (!this.statusEl) { return; }
    var line = document.createElement('span');
    line.textContent = msg + ' ';
    this.statusEl.appendChild(line);
  };

  SyncRow.prototype.frameCount = function () {
    if (this.frames > 0) { return this.frames; }
    var d = 0;
    this.videos.forEach(function (v) { if (isFinite(v.duration)) { d = Math.max(d, v.duration); } });
    return Math.max(1, Math.round(d * this.fps));
  };

  SyncRow.prototype.frameOf = function (t) {
    return Math.min(this.frameCount() - 1, Math.max(0, Math.floor(t * this.fps + 1e-4)));
  };

  SyncRow.prototype.timeOf = function (frame) { return (frame + 0.5) / this.fps; };

  SyncRow.prototype.clampFor = function (v, t) {
    var d = v.duration;
    if (isFinite(d) && d > 0) { return Math.max(0, Math.min(t, d - 0.5 / this.fps)); }
    return Math.max(0, t);
  };

  SyncRow.prototype.chooseLeader = function () {
    var best = this.leader, bestD = -1;
    this.videos.forEach(function (v) {
      if (isFinite(v.duration) && v.duration > bestD) { best = v; bestD = v.duration; }
    });
    this.leader = best;
  };

  SyncRow.prototype.bind = function () {
    var self = this;
    this.videos.forEach(function (v) {
      var onMeta = function () {
        if (!self.touched && self.start > 0) { v.currentTime = self.clampFor(v, self.timeOf(self.start)); }
        self.chooseLeader();
        if (self.scrub) { self.scrub.max = String(self.frameCount() - 1); }
        self.render();
      };
      v.addEventListener('loadedmetadata', onMeta);
      if (v.readyState >= 1) { onMeta(); }  // metadata arrived before this script ran: no event will come
      var failed = function () { self.report('could not load video ' + (v.getAttribute('src') || '') + '.'); };
      v.addEventListener('error', failed);
      if (v.error || v.networkState === 3) { failed(); }  // failed before this script ran
      v.addEventListener('ended', function () { self.onEnded(v); });
      v.addEventListener('timeupdate', function () { if (!self.playing) { self.render(); } });
      v.addEventListener('seeked', function () { if (!self.playing) { self.render(); } });
    });
    if (!this.videos.length) {
      Array.prototype.forEach.call(this.root.querySelectorAll('.controls button, .controls input, .controls select'),
        function (el) { el.disabled = true; });
      return;
    }
    this.root.querySelector('[data-act="play"]').addEventListener('click', function () { self.toggle(); });
    this.root.querySelector('[data-act="prev"]').addEventListener('click', function () { self.step(-1); });
    this.root.querySelector('[data-act="next"]').addEventListener('click', function () { self.step(1); });
    if (this.scrub) {
      this.scrub.addEventListener('input', function () {
        var f = parseInt(self.scrub.value, 10) || 0;  // read before pause() re-renders the scrubber
        self.pause(false);
        self.seekFrame(f);
      });
    }
    if (this.speedEl) {
      this.speedEl.addEventListener('change', function () {
        var r = parseFloat(self.speedEl.value) || 1;
        self.videos.forEach(function (v) { v.playbackRate = r; });
      });
    }
    this.root.addEventListener('keydown', function (e) {
      var tag = (e.target && e.target.tagName) || '';
      if (tag === 'INPUT' || tag === 'SELECT' || tag === 'BUTTON') { return; }
      if (e.key === ' ') { e.preventDefault(); self.toggle(); }
      else if (e.key === 'ArrowLeft') { e.preventDefault(); self.step(-1); }
      else if (e.key === 'ArrowRight') { e.preventDefault(); self.step(1); }
    });
  };

  SyncRow.prototype.toggle = function () { if (this.playing) { this.pause(true); } else { this.play(); } };

  SyncRow.prototype.play = function () {
    var self = this;
    if (!this.leader) { return; }
    this.touched = true;
    if (this.leader.ended || this.frameOf(this.leader.currentTime) >= this.frameCount() - 1) {
      this.seekAll(0);
    }
    var rate = parseFloat(this.speedEl ? this.speedEl.value : '1') || 1;
    this.playing = true;
    this.videos.forEach(function (v) {
      v.playbackRate = rate;
      if (v !== self.leader && v.currentTime >= v.duration - 0.5 / self.fps) { return; }
      var p = v.play();
      if (p && p.catch) {
        p.catch(function (err) {
          if (err && err.name === 'AbortError') { return; }
          self.report('cannot play ' + (v.getAttribute('src') || '') + ': ' + (err && err.message) + '.');
        });
      }
    });
    this.render();
    this.loop();
  };

  SyncRow.prototype.pause = function (align) {
    this.playing = false;
    if (this.raf) { cancelAnimationFrame(this.raf); this.raf = 0; }
    this.videos.forEach(function (v) { v.pause(); });
    if (align !== false && this.leader) { this.seekAll(this.leader.currentTime); }
    this.render();
  };

  SyncRow.prototype.seekAll = function (t) {
    var self = this;
    this.videos.forEach(function (v) { v.currentTime = self.clampFor(v, t); });
  };

  SyncRow.prototype.seekFrame = function (frame) {
    this.touched = true;
    var f = Math.max(0, Math.min(this.frameCount() - 1, frame));
    this.seekAll(this.timeOf(f));
    this.render(f);
  };

  SyncRow.prototype.step = function (k) {
    if (!this.leader) { return; }
    this.pause(false);
    this.seekFrame(this.frameOf(this.leader.currentTime) + k);
  };

  SyncRow.prototype.sync = function () {
    var self = this, L = this.leader;
    if (!L) { return; }
    var t = L.currentTime, tol = 0.5 / this.fps;
    this.videos.forEach(function (v) {
      if (v === L || v.seeking) { return; }
      var target = self.clampFor(v, t);
      if (Math.abs(v.currentTime - target) > tol) { v.currentTime = target; }
      if (v.playbackRate !== L.playbackRate) { v.playbackRate = L.playbackRate; }
      if (self.playing && v.paused && t < v.duration - tol) {
        var p = v.play();
        if (p && p.catch) { p.catch(function () {}); }
      }
    });
  };

  SyncRow.prototype.loop = function () {
    var self = this;
    if (!this.playing) { return; }
    this.sync();
    this.render();
    this.raf = requestAnimationFrame(function () { self.loop(); });
  };

  SyncRow.prototype.onEnded = function (v) {
    if (v !== this.leader || !this.playing) { return; }
    if (this.loopEl && this.loopEl.checked) {
      this.seekAll(0);
      this.play();
    } else {
      this.pause(false);
    }
  };

  SyncRow.prototype.render = function (frame) {
    if (!this.leader) { return; }
    var f = (frame !== undefined) ? frame : (this.touched ? this.frameOf(this.leader.currentTime)
                                                           : Math.min(this.start, this.frameCount() - 1));
    var n = this.frameCount();
    if (this.scrub && document.activeElement !== this.scrub) { this.scrub.value = String(f); }
    if (this.timeEl) {
      this.timeEl.textContent = 'frame ' + (f + 1) + ' / ' + n + ' \u00b7 ' + (f / this.fps).toFixed(2) + ' s';
    }
    if (this.playBtn) { this.playBtn.textContent = this.playing ? '\u275a\u275a Pause' : '\u25b6 Play'; }
  };

  function init() {
    var data = readData();
    var rows = Array.prototype.slice.call(document.querySelectorAll('.sync-row'));
    window.flowreelRows = rows.map(function (root, i) {
      return new SyncRow(root, (data.rows || [])[i]);
    });
  }

  if (document.readyState === 'loading') { document.addEventListener('DOMContentLoaded', init); } else { init(); }
}());
