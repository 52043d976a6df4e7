/* flowreel study entry page. Offline (file://, or a static host without `flowreel study serve`)
 * it lists the sets. Hosted, it sends the recruitment platform's URL parameters to the server,
 * which assigns the set (or finds the participant's own session again) and opens that set's page;
 * the session token travels in the URL fragment (never sent in a request line or a Referer).
 * Requests use XMLHttpRequest; a reply that is not JSON (a static host) means "offline". */
(function () {
  'use strict';
  var main = document.getElementById('entry');
  var study = main.getAttribute('data-study');
  var storeKey = 'flowreel-session:' + study;
  function $(id) { return document.getElementById(id); }
  function show(el, on) { el.classList.toggle('hidden', !on); }
  function say(text) { $('online-status').textContent = text; }
  if (!/^https?:$/.test(location.protocol)) { return; }

  /* POST `body` as JSON to `path`; calls done(status, json-or-null). status 0: no connection. */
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

  var params = {};
  new URLSearchParams(location.search).forEach(function (v, k) {
    if (/^[A-Za-z_]{1,32}$/.test(k) && Object.keys(params).length < 16) { params[k] = v.slice(0, 256); }
  });
  var resume = null;
  try { resume = window.localStorage.getItem(storeKey); } catch (e) { /* storage may be off */ }
  var body = {study: study, params: params};
  if (resume && /^[A-Za-z0-9_-]{20,64}$/.test(resume)) { body.resume = resume; }
  function attempt(n) {
    post('api/session', body, function (status, d) {
      if (status !== 0 && d === null && [429, 502, 503, 504].indexOf(status) < 0) { return; }  // static host: offline
      show($('offline'), false);
      show($('online'), true);
      if (status === 0 || status === 429 || status >= 500 || d === null) {
        say('Cannot reach the study server; retrying…');
        setTimeout(function () { attempt(n + 1); }, Math.min(10000, 1000 * (n + 1)));
        return;
      }
      if (status !== 200) { say(d.error || 'This study cannot be opened from this link.'); return; }
      if (d.preview) { say('Accept the HIT to start the survey.'); return; }
      try { window.localStorage.setItem(storeKey, d.session); } catch (e) { /* ignore */ }
      location.replace(d.page + '#session=' + encodeURIComponent(d.session));
    });
  }
  attempt(0);
}());
