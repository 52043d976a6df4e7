/* flowreel A/B survey: plays each pair, records the answers with the participant id and offers
 * them as JSON and CSV downloads (Blob + download link; works offline from file://). Progress is
 * kept in localStorage so a reload does not lose answers. No data leaves the browser. */
(function () {
  'use strict';
  var data = JSON.parse(document.getElementById('survey-data').textContent);
  var crit = data.criteria.map(function (c) { return c.id; });
  var storeKey = 'flowreel-survey:' + data.study + ':' + data.set;
  var st = {participant: '', index: 0, answers: {}, started: null, finished: null};
  var shownAt = 0;

  function $(id) { return document.getElementById(id); }
  function show(el, on) { el.classList.toggle('hidden', !on); }

  function save() {
    try { window.localStorage.setItem(storeKey, JSON.stringify(st)); } catch (e) { /* storage may be off */ }
  }
  function restore(pid) {
    try {
      var old = JSON.parse(window.localStorage.getItem(storeKey) || 'null');
      if (old && old.participant === pid && old.answers) { st = old; st.finished = null; return true; }
    } catch (e) { /* ignore */ }
    return false;
  }

  function answered(i) {
    var a = st.answers[data.trials[i].id] || {};
    return crit.every(function (c) { return a[c] && a[c].choice; });
  }

  function setVideo(video, src) {
    if (video.getAttribute('src') !== src) { video.setAttribute('src', src); }
    try { video.currentTime = 0; } catch (e) { /* not loaded yet */ }
    var p = video.play();
    if (p && p.catch) { p.catch(function () { /* autoplay may be refused until a click */ }); }
  }

  function render() {
    var t = data.trials[st.index];
    $('progress').textContent = 'Pair ' + (st.index + 1) + ' of ' + data.trials.length;
    $('video-error').textContent = '';
    show($('source-box'), !!t.source);
    if (t.source) { setVideo($('source-video'), t.source); } else { $('source-video').removeAttribute('src'); }
    show($('source-text-box'), !!t.source_prompt);
    $('source-text').textContent = t.source_prompt || '';
    show($('target-box'), !!t.prompt);
    $('target-text').textContent = t.prompt || '';
    setVideo($('pair-video'), t.clip);
    var a = st.answers[t.id] || {};
    Array.prototype.forEach.call(document.querySelectorAll('#questions input[type=radio]'), function (r) {
      var c = r.name.slice(2);
      r.checked = !!(a[c] && a[c].choice === r.value);
    });
    $('back').disabled = st.index === 0;
    $('next').disabled = !answered(st.index);
    $('next').textContent = st.index === data.trials.length - 1 ? 'Finish' : 'Next';
    shownAt = Date.now();
    window.scrollTo(0, 0);
  }

  function finish() {
    st.finished = new Date().toISOString();
    save();
    show($('trial'), false);
    show($('done'), true);
    Array.prototype.forEach.call(document.querySelectorAll('video'), function (v) { v.pause(); });
  }

  function payload() {
    var answers = [];
    data.trials.forEach(function (t) {
      var a = st.answers[t.id] || {};
      crit.forEach(function (c) {
        if (a[c]) { answers.push({trial: t.id, criterion: c, choice: a[c].choice, time_ms: a[c].time_ms}); }
      });
    });
    return {format: data.format, version: data.version, study: data.study, set: data.set,
            participant: st.participant, started: st.started, finished: st.finished,
            user_agent: navigator.userAgent, answers: answers};
  }

  function csvCell(v) {
    var s = (v === null || v === undefined) ? '' : String(v);
    if (/^[=+\-@\t\r]/.test(s)) { s = "'" + s; }  // no spreadsheet formulas
    return '"' + s.replace(/"/g, '""') + '"';
  }

  function toCsv(p) {
    var lines = ['study,set,participant,trial,criterion,choice,time_ms'];
    p.answers.forEach(function (a) {
      lines.push([p.study, p.set, p.participant, a.trial, a.criterion, a.choice, a.time_ms].map(csvCell).join(','));
    });
    return lines.join('\r\n') + '\r\n';
  }

  function fileBase() {
    var pid = st.participant.replace(/[^A-Za-z0-9_-]+/g, '_').slice(0, 40) || 'anonymous';
    return 'responses-' + data.study + '-set' + data.set + '-' + pid;
  }

  function download(text, name, type) {
    var blob = new Blob([text], {type: type});
    var url = URL.createObjectURL(blob);
    var a = document.createElement('a');
    a.href = url;
    a.download = name;
    document.body.appendChild(a);
    a.click();
    setTimeout(function () { URL.revokeObjectURL(url); a.remove(); }, 2000);
    $('dl-note').textContent = 'Saved ' + name + ' to your downloads folder.';
  }

  $('pid').addEventListener('input', function () { $('start').disabled = !$('pid').value.trim(); });
  $('start').addEventListener('click', function () {
    var pid = $('pid').value.trim().slice(0, 64);
    if (!pid) { return; }
    if (!restore(pid)) {
      st = {participant: pid, index: 0, answers: {}, started: new Date().toISOString(), finished: null};
    }
    save();
    show($('intro'), false);
    show($('trial'), true);
    render();
  });
  Array.prototype.forEach.call(document.querySelectorAll('#questions input[type=radio]'), function (r) {
    r.addEventListener('change', function () {
      var t = data.trials[st.index];
      var a = st.answers[t.id] = st.answers[t.id] || {};
      a[r.name.slice(2)] = {choice: r.value, time_ms: Date.now() - shownAt};
      save();
      $('next').disabled = !answered(st.index);
    });
  });
  $('next').addEventListener('click', function () {
    if (!answered(st.index)) { return; }
    if (st.index >= data.trials.length - 1) { finish(); return; }
    st.index += 1;
    save();
    render();
  });
  $('back').addEventListener('click', function () {
    if (st.index > 0) { st.index -= 1; save(); render(); }
  });
  $('replay').addEventListener('click', function () {
    ['source-video', 'pair-video'].forEach(function (id) {
      var v = $(id);
      if (v.getAttribute('src')) { v.currentTime = 0; var p = v.play(); if (p && p.catch) { p.catch(function () {}); } }
    });
  });
  ['source-video', 'pair-video'].forEach(function (id) {
    $(id).addEventListener('error', function () {
      $('video-error').textContent = 'A video could not be played; please tell the person running the study.';
    });
  });
  $('dl-json').addEventListener('click', function () {
    download(JSON.stringify(payload(), null, 1), fileBase() + '.json', 'application/json');
  });
  $('dl-csv').addEventListener('click', function () {
    download(toCsv(payload()), fileBase() + '.csv', 'text/csv');
  });
}());
