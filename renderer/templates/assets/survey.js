/* flowreel A/B survey: plays each pair and records the answers. Offline (file:// or a static host)
 * the participant types an id and downloads the answers as JSON / CSV (Blob + download link);
 * progress is kept in localStorage so a reload does not lose answers, and no data leaves the
 * browser. Hosted by `flowreel study serve` (a session token in the URL fragment or localStorage)
 * every answer is sent to the server as it is given (XMLHttpRequest, one request at a time, retried
 * until acknowledged; the server stores each trial idempotently), a reload resumes from the
 * server's copy, and the end page shows the completion code or link the server returns. The
 * downloads stay as a fallback. */
(function () {
  'use strict';
  var data = JSON.parse(document.getElementById('survey-data').textContent);
  var crit = data.criteria.map(function (c) { return c.id; });
  var storeKey = 'flowreel-survey:' + data.study + ':' + data.set;
  var st = {participant: '', index: 0, answers: {}, started: null, finished: null};
  var shownAt = 0;
  var sessionKey = 'flowreel-session:' + data.study;
  var online = null;  // {session, outcome} when hosted
  var queue = [];     // answers not yet acknowledged by the server: {trial, choices, time_ms}
  var sending = false;
  var finishing = false;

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

  /* POST `body` as JSON to `path`; done(status, json-or-null). status 0: no connection. */
  function post(path, body, done) {
    var x = new XMLHttpRequest();
    x.open('POST', path, true);
    x.setRequestHeader('Content-Type', 'application/json');
    x.timeout = 15000;
    x.onload = function () {
      var d = null;
      if (/^application\/json/.test(x.getResponseHeader('Content-Type') || '')) {
        try { d = JSON.parse(x.responseText); } catch (e) { d = null; }
      }
      done(x.status, d);
    };
    x.onerror = x.ontimeout = function () { done(0, null); };
    x.send(JSON.stringify(body));
  }
  function transient(status) { return status === 0 || status === 429 || status >= 500; }
  /* A reply that is not JSON and not a gateway/overload error: no study server (a static host). */
  function notServer(status, d) { return status !== 0 && d === null && [429, 502, 503, 504].indexOf(status) < 0; }

  function saveStatus(text) { $('save-status').textContent = text; }

  function enqueue(trial) {
    var a = st.answers[trial] || {};
    var choices = {};
    var ms = null;
    crit.forEach(function (c) { if (a[c]) { choices[c] = a[c].choice; ms = a[c].time_ms; } });
    if (!Object.keys(choices).length) { return; }
    queue = queue.filter(function (q) { return q.trial !== trial || q.inflight; });
    queue.push({trial: trial, choices: choices, time_ms: ms});
    pump(0);
  }

  /* Send the queue, oldest first, one request at a time; retry with a growing delay. */
  function pump(tries) {
    if (!online || sending || !queue.length) {
      if (online && !queue.length && finishing) { finishOnline(0); }
      return;
    }
    sending = true;
    var q = queue[0];
    q.inflight = true;
    post('api/answer', {study: data.study, session: online.session, trial: q.trial, choices: q.choices,
                        time_ms: q.time_ms}, function (status, d) {
      sending = false;
      q.inflight = false;
      if (transient(status)) {
        saveStatus('Not saved yet (no connection); retrying…');
        setTimeout(function () { pump(tries + 1); }, Math.min(10000, 500 * (tries + 1)));
        return;
      }
      queue.shift();
      if (status === 200) {
        saveStatus(queue.length ? 'Saving…' : 'Saved');
      } else if (d && d.status === 'finished') {
        queue = [];
        refresh();
        return;
      } else {
        saveStatus((d && d.error) || 'The server refused this answer');
      }
      pump(0);
    });
  }

  function finishOnline(tries) {
    post('api/finish', {study: data.study, session: online.session}, function (status, d) {
      if (transient(status)) {
        $('dl-note').textContent = 'Cannot reach the study server; retrying…';
        setTimeout(function () { finishOnline(tries + 1); }, Math.min(10000, 1000 * (tries + 1)));
        return;
      }
      finishing = false;
      if (status === 200 && d) { showOutcome(d); return; }
      $('dl-note').textContent = (d && d.error) || 'The server did not accept the end of the survey.';
    });
  }

  function showOutcome(d) {
    var out = d.outcome || {};
    show($('intro'), false);
    show($('trial'), false);
    show($('done'), true);
    show($('done-online'), true);
    show($('done-offline'), false);
    $('dl-note').textContent = '';
    $('done-message').textContent = d.status === 'screened_out'
      ? 'Your answers have been saved. Unfortunately this survey has ended for you.'
      : 'Your answers have been saved.';
    show($('done-code-box'), !!out.code);
    $('done-code').textContent = out.code || '';
    show($('done-link-box'), !!out.redirect);
    if (out.redirect) {
      $('done-link').setAttribute('href', out.redirect);
      $('done-link').textContent = {prolific: 'Return to Prolific to complete your submission',
                                    mturk: 'Submit the HIT', sona: 'Return to SONA for your credit'}[d.platform]
                                   || 'Continue';
    }
    st.finished = st.finished || new Date().toISOString();
    save();
    Array.prototype.forEach.call(document.querySelectorAll('video'), function (v) { v.pause(); });
  }

  function finish() {
    st.finished = new Date().toISOString();
    save();
    show($('trial'), false);
    show($('done'), true);
    Array.prototype.forEach.call(document.querySelectorAll('video'), function (v) { v.pause(); });
    if (online) {
      $('dl-note').textContent = 'Saving your answers…';
      finishing = true;
      pump(0);
    }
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
    if (online) {
      show($('intro'), false);
      show($('trial'), true);
      render();
      return;
    }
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
      if (online) { saveStatus('Saving…'); enqueue(t.id); }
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

  /* Hosted: the session from the URL fragment (set by the entry page) or localStorage. */
  function sessionToken() {
    var m = /(?:^#|&)session=([A-Za-z0-9_-]{20,64})(?:&|$)/.exec(location.hash);
    if (m) { return m[1]; }
    try {
      var s = window.localStorage.getItem(sessionKey);
      if (s && /^[A-Za-z0-9_-]{20,64}$/.test(s)) { return s; }
    } catch (e) { /* ignore */ }
    return null;
  }

  /* The server's copy of this participant: go to the right set, restore answers, resume. */
  function applyState(d, session) {
    if (d.set !== data.set) { location.replace(d.page + '#session=' + encodeURIComponent(session)); return; }
    online = {session: session};
    try { window.localStorage.setItem(sessionKey, session); } catch (e) { /* ignore */ }
    var mine = JSON.parse(JSON.stringify(st.session === session ? st.answers : {}));
    st = {participant: d.participant || 'anonymous', session: session, index: 0, answers: {},
          started: st.started || new Date().toISOString(), finished: null};
    Object.keys(d.answers || {}).forEach(function (tid) {
      var a = st.answers[tid] = {};
      Object.keys(d.answers[tid]).forEach(function (c) { a[c] = {choice: d.answers[tid][c], time_ms: null}; });
    });
    if (d.status !== 'active') { save(); showOutcome(d); return; }
    // Answers given here but never acknowledged (connection lost, then a reload): send them now.
    Object.keys(mine).forEach(function (tid) {
      var a = st.answers[tid] = st.answers[tid] || {};
      var differs = false;
      crit.forEach(function (c) {
        if (mine[tid][c] && (!a[c] || a[c].choice !== mine[tid][c].choice)) { a[c] = mine[tid][c]; differs = true; }
      });
      if (differs && data.trials.some(function (t) { return t.id === tid; })) { enqueue(tid); }
    });
    var first = 0;
    while (first < data.trials.length - 1 && answered(first)) { first += 1; }
    st.index = first;
    save();
    show($('pid-row'), false);
    $('start').disabled = false;
    $('start').textContent = first > 0 ? 'Continue' : 'Start';
    $('online-note').textContent = first > 0 ? 'Welcome back: you continue where you left off.' : '';
  }

  function refresh() {
    var session = online ? online.session : sessionToken();
    post('api/state', {study: data.study, session: session}, function (status, d) {
      if (notServer(status, d)) { return; }  // offline: the participant types an id
      if (transient(status)) { setTimeout(refresh, 2000); return; }
      if (status === 200 && d) { applyState(d, session); return; }
      $('online-note').textContent = (d && d.error === 'unknown session')
        ? 'This survey link has expired; please open the study link again.'
        : ((d && d.error) || 'The study server refused this page.');
      $('start').disabled = true;
    });
  }

  if (/^https?:$/.test(location.protocol)) {
    try { st = JSON.parse(window.localStorage.getItem(storeKey) || 'null') || st; } catch (e) { /* ignore */ }
    if (sessionToken()) {
      refresh();
    } else {
      // A set page opened directly: when the study is hosted, go through the entry page.
      post('api/hello', {study: data.study}, function (status, d) {
        if (status === 200 && d && d.hosted) { location.replace('index.html' + location.search); }
      });
    }
  }
}());
