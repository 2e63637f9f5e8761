// The web labeler's page: sign in with a token, then compare pairs of clips.
//
// Every request carries the token in an Authorization header; tools/labeler/serve.py
// forwards it to the run's LabelingService as the call's bearer token. The cycle is the
// API's: LeaseQuery (a long poll while there is nothing to label) -> GetClip twice (once, for
// a query's side-by-side composite where the run renders them) -> SubmitLabel with a fresh
// request id, retried with the same id after a network failure.
// The API cannot withdraw a label, so undo happens before it is sent: a label waits on the
// page for serve.py's --undo-seconds (its lease still held) while the next pair is shown.
'use strict';

(() => {
  const TOKEN_KEY = 'prefdist.labeler.token';
  const COUNT_KEY = 'prefdist.labeler.session-labels';
  const HELD_KEY = 'prefdist.labeler.held';
  const LEASE_WAIT_S = 20;
  const STATS_EVERY_MS = 2000;
  const ERROR_SHOWN_MS = 15000;
  const KEYS = {ArrowLeft: 'left', ArrowRight: 'right', ArrowUp: 'tie', ArrowDown: 'incomparable'};
  const NAMES = {
    left: 'left is better', right: 'right is better', tie: 'tie', incomparable: "can't tell",
  };
  const UNDO_META = document.querySelector('meta[name="prefdist-undo-seconds"]');
  const UNDO_S = Math.max(0, Number(UNDO_META && UNDO_META.content) || 0); // 0: no undo
  // Served for one of several runs (serve.py with several --target): its API is under /run/NAME.
  const BASE = (location.pathname.match(/^\/run\/[^/]+/) || [''])[0];

  const $ = (id) => document.getElementById(id);
  const videos = [$('left-video'), $('right-video')]; // a query's two clips, played in step
  const both = $('both-video'); // or its side-by-side composite, where the run renders one
  const allVideos = [...videos, both];
  const buttons = [...document.querySelectorAll('#controls button')];

  let token = sessionStorage.getItem(TOKEN_KEY);
  let me = null; // {labeler_id, role}
  let generation = 0; // bumped at sign-in and sign-out: loops of an older one stop
  let turn = 0; // bumped by an undo, which takes the screen back: label loops of an older one stop
  let current = null; // {query, urls, expiresAt}
  let pending = null; // the label waiting out its undo window: {pair, choice, id, gen, deadline, timer}
  let leaseAbort = null;
  let statsTimer = null;
  let loops = 0;
  let sessionLabels = Number(sessionStorage.getItem(COUNT_KEY) || 0);
  // Queries this tab holds a lease on, released when the tab goes away or reloads.
  const held = new Set(JSON.parse(sessionStorage.getItem(HELD_KEY) || '[]'));

  class ApiError extends Error {
    constructor(status, code, message) {
      super(message);
      this.status = status; // 0: no answer (network)
      this.code = code; // the gRPC status code name, or NETWORK
    }

    get retryable() {
      return this.status === 0 || [429, 502, 503, 504].includes(this.status);
    }

    toString() {
      return `${this.code}: ${this.message}`;
    }
  }

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
  const backoff = (n) => Math.min(1000 * 2 ** Math.max(0, n - 1), 10000);
  const short = (id) => (id.length > 12 ? `${id.slice(0, 12)}…` : id);

  async function api(method, path, body, opts = {}) {
    const headers = {Authorization: `Bearer ${opts.token || token}`};
    const init = {method, headers, cache: 'no-store', signal: opts.signal, keepalive: !!opts.keepalive};
    if (body !== undefined) {
      headers['Content-Type'] = 'application/json';
      init.body = JSON.stringify(body);
    }
    let resp;
    try {
      resp = await fetch(BASE + path, init);
    } catch (e) {
      if (e.name === 'AbortError') throw e;
      throw new ApiError(0, 'NETWORK', `no answer from the labeler server (${e.message})`);
    }
    if (!resp.ok) {
      let code = `HTTP_${resp.status}`;
      let message = resp.statusText || 'the request failed';
      try {
        const j = await resp.json();
        code = j.error.code;
        message = j.error.message;
      } catch (_) { /* not one of our JSON errors */ }
      throw new ApiError(resp.status, code, message);
    }
    try {
      return opts.blob ? await resp.blob() : await resp.json();
    } catch (e) {
      if (e.name === 'AbortError') throw e;
      throw new ApiError(0, 'NETWORK', `the answer was cut off (${e.message})`);
    }
  }

  function requestId() {
    if (crypto.randomUUID) return crypto.randomUUID(); // secure contexts (https, localhost)
    const b = crypto.getRandomValues(new Uint8Array(16));
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    const h = [...b].map((x) => x.toString(16).padStart(2, '0')).join('');
    return `${h.slice(0, 8)}-${h.slice(8, 12)}-${h.slice(12, 16)}-${h.slice(16, 20)}-${h.slice(20)}`;
  }

  // -- what is shown ----------------------------------------------------------------------
  function setState(state) {
    document.body.dataset.state = state;
    $('waiting').hidden = state !== 'waiting';
    $('pair').hidden = !['loading', 'ready', 'submitting'].includes(state);
    $('pair').style.opacity = state === 'loading' ? '0.4' : '';
    for (const b of buttons) {
      b.disabled = state !== 'ready';
      if (state === 'ready') b.classList.remove('chosen');
    }
  }

  let messageTimer = null;
  function showMessage(text, kind = '') {
    const m = $('message');
    m.textContent = text;
    m.className = kind;
    m.hidden = false;
    clearTimeout(messageTimer);
    if (kind !== 'warn') messageTimer = setTimeout(() => { m.hidden = true; }, 5000);
  }

  let errorTimer = null;
  function showError(text) {
    const e = $('error');
    e.textContent = text;
    e.hidden = false;
    clearTimeout(errorTimer);
    errorTimer = setTimeout(() => { e.hidden = true; }, ERROR_SHOWN_MS);
  }

  function showTask(task) {
    $('task-name').textContent = task && task.name ? `— ${task.name} (${task.env_id})` : '';
    $('task-text').textContent = (task && task.instructions) || '(The run gives no instructions.)';
  }

  function saveHeld() {
    sessionStorage.setItem(HELD_KEY, JSON.stringify([...held]));
  }

  function release(queryId, keepalive = false) {
    held.delete(queryId);
    saveHeld();
    return api('POST', '/api/release', {query_id: queryId}, {keepalive}).catch(() => {});
  }

  function clearCurrent() {
    if (current) for (const url of current.urls) URL.revokeObjectURL(url);
    current = null;
    for (const v of allVideos) {
      v.pause();
      v.removeAttribute('src');
      v.load();
    }
    delete document.body.dataset.queryId;
    delete document.body.dataset.layout;
    $('query-id').textContent = '';
  }

  // -- playing the pair in step -----------------------------------------------------------
  // A query with a side-by-side composite is shown with that alone: one video, so that no
  // player can let its halves drift apart (its left half is the query's left clip; the label
  // still names the query's sides). Without one, its two clips play in two videos.
  const sideBySide = (query) => !!query.side_by_side;
  const videosOf = (query) => (sideBySide(query) ? [both] : videos);

  function clipsOf(query) {
    return sideBySide(query) ? [[query.side_by_side, 'side-by-side']]
      : [[query.left, 'left'], [query.right, 'right']];
  }

  // Both start together; the shorter clip holds its last frame until the longer one ends,
  // then both start again. (A composite was rendered holding it: it restarts when it ends.)
  function playBoth() {
    if (!current) return;
    const shown = videosOf(current.query);
    for (const v of shown) {
      v.dataset.ended = '';
      v.currentTime = 0;
    }
    Promise.all(shown.map((v) => v.play())).catch((e) => {
      if (e.name === 'NotAllowedError') {
        showMessage('Your browser blocked autoplay: click a clip to play both.', 'warn');
      }
    });
  }

  for (const v of allVideos) {
    v.addEventListener('ended', () => {
      v.dataset.ended = '1';
      const shown = current ? videosOf(current.query) : [];
      if (shown.includes(v) && shown.every((x) => x.dataset.ended === '1')) {
        loops += 1;
        document.body.dataset.loops = String(loops);
        playBoth();
      }
    });
    v.addEventListener('click', () => { if (current) playBoth(); });
  }

  function loadVideo(video, url, side) {
    return new Promise((resolve, reject) => {
      const done = (ok, why) => {
        clearTimeout(timer);
        video.removeEventListener('loadeddata', onData);
        video.removeEventListener('error', onError);
        if (ok) resolve(); else reject(new ApiError(0, 'MEDIA_ERROR', `the ${side} clip cannot be played here (${why})`));
      };
      const onData = () => done(true);
      const onError = () => done(false, video.error ? `media error ${video.error.code}${video.error.message ? `: ${video.error.message}` : ''}` : 'unknown error');
      const timer = setTimeout(() => done(false, 'it did not load within 15 s'), 15000);
      video.addEventListener('loadeddata', onData);
      video.addEventListener('error', onError);
      video.src = url;
      video.load();
    });
  }

  // -- the labeling cycle ----------------------------------------------------------------
  async function fetchClip(clip, side) {
    if (!clip.clip_id) throw new ApiError(0, 'NO_CLIP', `the ${side} clip is not rendered`);
    try {
      return await api('GET', `/api/clip/${encodeURIComponent(clip.clip_id)}`, undefined, {blob: true});
    } catch (e) {
      if (e instanceof ApiError) e.message = `the ${side} clip: ${e.message}`;
      throw e;
    }
  }

  // Make `pair` the one on screen, loading: loadPair loads its fetched clips, play starts them.
  function showPair(pair) {
    current = pair;
    const composite = sideBySide(pair.query);
    document.body.dataset.layout = composite ? 'side-by-side' : 'separate';
    $('left-figure').hidden = composite;
    $('right-figure').hidden = composite;
    $('both-figure').hidden = !composite;
    document.body.dataset.queryId = pair.query.query_id;
    $('query-id').textContent = `query ${pair.query.query_id}`;
    showTask(pair.query.task);
    setState('loading');
  }

  function loadPair(pair) {
    const {query} = pair;
    if (sideBySide(query)) {
      sizeComposite(query);
    } else {
      [query.left, query.right].forEach((clip, i) => {
        videos[i].style.aspectRatio = clip.width && clip.height ? `${clip.width} / ${clip.height}` : '';
      });
    }
    const shown = videosOf(query);
    return Promise.all(clipsOf(query).map(([, side], i) => loadVideo(shown[i], pair.urls[i], side)));
  }

  // A composite is the left clip, a gap, then the right clip: the captions' columns take
  // those widths, and the figure the video's shape, so each caption sits under its half.
  function sizeComposite(query) {
    const c = query.side_by_side;
    const figure = $('both-figure');
    if (c.width && c.height) figure.style.setProperty('--aspect', `${c.width} / ${c.height}`);
    else figure.style.removeProperty('--aspect');
    const l = query.left.width;
    const r = query.right.width;
    $('both-captions').style.gridTemplateColumns = l && r && c.width >= l + r
      ? `${l}fr ${c.width - l - r}fr ${r}fr` : '';
  }

  function play(pair, stale) {
    loops = 0;
    document.body.dataset.loops = '0';
    setState('ready');
    playBoth();
    if (pair.expiresAt) {
      const ms = Math.max(0, pair.expiresAt * 1000 - Date.now());
      setTimeout(() => {
        if (current === pair && !stale()) {
          showMessage('This pair has been open a while: its lease ran out. Your answer still '
            + 'counts unless someone else holds the pair now or has answered it.', 'warn');
        }
      }, ms);
    }
  }

  // Show a leased query; false when its clips cannot be fetched or played.
  async function present(query, expiresAt, stale) {
    const pair = {query, urls: [], expiresAt};
    showPair(pair);
    try {
      const blobs = await Promise.all(clipsOf(query).map(([clip, side]) => fetchClip(clip, side)));
      if (stale()) return false;
      pair.urls = blobs.map((b) => URL.createObjectURL(b));
      await loadPair(pair);
    } catch (e) {
      if (stale()) return false;
      if (e.code === 'UNAUTHENTICATED') {
        signOut(`Signed out: ${e}`);
        return false;
      }
      showError(`Could not show query ${short(query.query_id)}: ${e}. Skipped it (it goes back `
        + 'to the pool for now); carrying on with the next pair.');
      clearCurrent();
      return false;
    }
    if (stale()) return false;
    play(pair, stale);
    return true;
  }

  async function labelLoop(gen) {
    const myTurn = turn;
    const stale = () => gen !== generation || myTurn !== turn;
    let broken = null; // a query that could not be shown: released once the next is leased
    let failures = 0; // in a row, for backing off
    try {
      while (!stale()) {
        let r;
        const asked = Date.now();
        try {
          leaseAbort = new AbortController();
          // Ask at once first, and long-poll only once the page shows that it is waiting;
          // while holding a broken query, never wait: the next one, if any, comes first.
          const waiting = document.body.dataset.state === 'waiting';
          const wait = !broken && waiting ? LEASE_WAIT_S : 0;
          r = await api('POST', '/api/lease', {wait_s: wait}, {signal: leaseAbort.signal});
        } catch (e) {
          if (stale()) return;
          if (e.code === 'UNAUTHENTICATED' || e.code === 'PERMISSION_DENIED') {
            signOut(`Signed out: ${e}`);
            return;
          }
          failures += 1;
          showError(`Could not ask for a pair of clips: ${e}. Trying again…`);
          await sleep(backoff(failures));
          continue;
        }
        if (stale()) {
          if (r.query) release(r.query.query_id);
          return;
        }
        if (r.query) {
          held.add(r.query.query_id);
          saveHeld();
        }
        if (broken) {
          release(broken);
          broken = null;
        }
        if (!r.query) {
          const longPoll = document.body.dataset.state === 'waiting';
          setState('waiting');
          if (failures) await sleep(backoff(failures)); // after a broken query: not at once
          else if (longPoll && Date.now() - asked < 1000) {
            // It answered without waiting: wait as it says (the time until a leased pair may
            // come back, or 1 s), but never longer than a long poll would have.
            await sleep(1000 * Math.min(LEASE_WAIT_S, Math.max(1, r.retry_after_s || 1)));
          }
          continue;
        }
        if (await present(r.query, r.lease_expire_time, stale)) return; // a label (choose) starts the next round
        if (stale()) return;
        broken = r.query.query_id;
        failures += 1;
      }
    } finally {
      // Stopped by an undo, the loop still gives its broken query back (a sign-out has).
      if (broken && held.has(broken)) release(broken);
    }
  }

  // Send a label, retrying with the same request id while no answer comes; true when the
  // page carries on (no sign-out meanwhile).
  async function submit(query, choice, id, gen) {
    let result = null;
    let failure = null;
    for (let attempt = 1; ; attempt += 1) {
      try {
        result = await api('POST', '/api/label', {query_id: query.query_id, choice, request_id: id});
        break;
      } catch (e) {
        if (gen !== generation) return false;
        if (!e.retryable) {
          failure = e;
          break;
        }
        showMessage(`Saving your label (${NAMES[choice]}) failed (${e}); retrying with the same `
          + `request id, attempt ${attempt + 1}…`, 'warn');
        await sleep(backoff(attempt));
        if (gen !== generation) return false;
      }
    }
    held.delete(query.query_id);
    saveHeld();
    if (failure) {
      if (failure.code === 'UNAUTHENTICATED') {
        signOut(`Signed out: ${failure}`);
        return false;
      }
      showError(`Your label for query ${short(query.query_id)} was not stored: ${failure}. `
        + 'Moving on to the next pair.');
      release(query.query_id);
    } else {
      sessionLabels += 1;
      sessionStorage.setItem(COUNT_KEY, String(sessionLabels));
      $('session-count').textContent = String(sessionLabels);
      document.body.dataset.lastLabel = `${query.query_id} ${choice}`;
      showMessage(`✓ Saved: ${NAMES[choice]} (query ${short(query.query_id)}`
        + `${result.duplicate ? ', already stored' : ''}).`);
    }
    return true;
  }

  async function choose(choice) {
    if (!current || document.body.dataset.state !== 'ready') return;
    const gen = generation;
    const id = requestId(); // one per label; every retry of it sends the same
    if (UNDO_S > 0) {
      hold(current, choice, id, gen);
      return;
    }
    const query = current.query;
    setState('submitting');
    const button = buttons.find((b) => b.dataset.choice === choice);
    if (button) button.classList.add('chosen');
    if (!await submit(query, choice, id, gen)) return;
    clearCurrent();
    refreshStats();
    labelLoop(gen);
  }

  // -- undo: a label waits out its window, its pair's clips and lease kept, while the next
  // pair is shown ----------------------------------------------------------------------------
  function hold(pair, choice, id, gen) {
    sendPending(); // only the last label can be undone
    current = null; // its clips stay alive for an undo
    clearCurrent();
    setState('loading');
    pending = {pair, choice, id, gen, deadline: Date.now() + UNDO_S * 1000, timer: null};
    document.body.dataset.heldQuery = pair.query.query_id;
    $('undo').hidden = false;
    countDown();
    labelLoop(gen);
  }

  function countDown() {
    const left = pending.deadline - Date.now();
    if (left <= 0) {
      sendPending();
      return;
    }
    const name = NAMES[pending.choice];
    $('undo-text').textContent = `${name[0].toUpperCase()}${name.slice(1)} — saving in `
      + `${Math.ceil(left / 1000)} s`;
    pending.timer = setTimeout(countDown, left % 1000 || 1000); // at the next whole second
  }

  function takePending() {
    const p = pending;
    if (!p) return null;
    pending = null;
    clearTimeout(p.timer);
    $('undo').hidden = true;
    delete document.body.dataset.heldQuery;
    return p;
  }

  function sendPending() {
    const p = takePending();
    if (!p) return;
    for (const url of p.pair.urls) URL.revokeObjectURL(url);
    submit(p.pair.query, p.choice, p.id, p.gen).then((carryOn) => { if (carryOn) refreshStats(); });
  }

  // The page goes away or signs out: the held label goes now, in one try that outlives the
  // page. Its query leaves `held` so that no release (here, or after a reload) lets someone
  // else lease it before the label arrives; the label ends the lease, or, should it fail
  // while the page is still here, the lease is given back.
  function sendPendingNow() {
    const p = takePending();
    if (!p) return;
    for (const url of p.pair.urls) URL.revokeObjectURL(url);
    const queryId = p.pair.query.query_id;
    held.delete(queryId);
    saveHeld();
    const t = token;
    api('POST', '/api/label', {query_id: queryId, choice: p.choice, request_id: p.id}, {keepalive: true})
      .catch(() => api('POST', '/api/release', {query_id: queryId}, {token: t, keepalive: true}))
      .catch(() => {});
  }

  async function undo() {
    const p = takePending();
    if (!p) return;
    turn += 1;
    if (leaseAbort) leaseAbort.abort();
    if (current) release(current.query.query_id); // the next pair goes back for the undone one
    clearCurrent();
    const gen = generation;
    const myTurn = turn;
    const stale = () => gen !== generation || myTurn !== turn;
    showPair(p.pair);
    showMessage(`Undone: your answer (${NAMES[p.choice]}) for query ${short(p.pair.query.query_id)} `
      + 'was not sent; choose again.');
    try {
      await loadPair(p.pair);
    } catch (e) {
      if (stale()) return;
      showError(`Could not show query ${short(p.pair.query.query_id)} again: ${e}. Gave it back `
        + '(it goes back to the pool for now); carrying on with the next pair.');
      clearCurrent();
      release(p.pair.query.query_id);
      labelLoop(gen);
      return;
    }
    if (!stale()) play(p.pair, stale);
  }

  // -- progress -----------------------------------------------------------------------------
  async function refreshStats() {
    if (!token || !me) return;
    try {
      const s = await api('GET', '/api/stats');
      const mine = (s.labelers || []).find((l) => l.labeler_id === me.labeler_id);
      $('my-count').textContent = String(mine ? mine.labels : 0);
      $('waiting-count').textContent = String(s.pending);
      $('available-count').textContent = s.available === null ? '–' : String(s.available);
    } catch (e) {
      if (e.code === 'UNAUTHENTICATED') signOut(`Signed out: ${e}`);
      // Anything else shows up in the labeling cycle too; counts just go stale meanwhile.
    }
  }

  function statsLoop(gen) {
    if (gen !== generation) return;
    refreshStats().finally(() => {
      statsTimer = setTimeout(() => statsLoop(gen), STATS_EVERY_MS);
    });
  }

  // -- signing in and out -------------------------------------------------------------------
  async function signIn(t) {
    const who = await api('GET', '/api/identity', undefined, {token: t});
    if (who.role === 'oracle') {
      throw new ApiError(403, 'PERMISSION_DENIED', `${who.labeler_id} has an oracle-role token, `
        + 'which is for programs; sign in with a labeler token');
    }
    token = t;
    me = who;
    sessionStorage.setItem(TOKEN_KEY, t);
    generation += 1;
    $('who').textContent = `Signed in as ${who.labeler_id} (${who.role})`;
    $('session-count').textContent = String(sessionLabels);
    $('signin').hidden = true;
    $('account').hidden = false;
    $('app').hidden = false;
    $('signin-error').hidden = true;
    setState('loading');
    $('pair').hidden = true;
    statsLoop(generation);
    labelLoop(generation);
  }

  function signOut(why) {
    sendPendingNow();
    generation += 1;
    if (leaseAbort) leaseAbort.abort();
    clearTimeout(statsTimer);
    for (const id of [...held]) release(id);
    clearCurrent();
    token = null;
    me = null;
    sessionStorage.removeItem(TOKEN_KEY);
    sessionLabels = 0; // a new sign-in is a new session (a reload is not)
    sessionStorage.removeItem(COUNT_KEY);
    setState('signin');
    $('app').hidden = true;
    $('account').hidden = true;
    $('signin').hidden = false;
    const err = $('signin-error');
    err.textContent = why || '';
    err.hidden = !why;
    $('token').value = '';
    $('token').focus();
  }

  $('signin-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const t = $('token').value.trim();
    if (!t) return;
    $('signin-button').disabled = true;
    try {
      await signIn(t);
    } catch (e) {
      const err = $('signin-error');
      err.textContent = `Sign-in failed: ${e}`;
      err.hidden = false;
    } finally {
      $('signin-button').disabled = false;
    }
  });
  $('signout').addEventListener('click', () => signOut(''));

  for (const b of buttons) b.addEventListener('click', () => choose(b.dataset.choice));
  $('undo-button').addEventListener('click', undo);
  document.addEventListener('keydown', (ev) => {
    const choice = KEYS[ev.key];
    const isUndo = ev.key === 'Backspace' && UNDO_S > 0;
    if ((!choice && !isUndo) || ev.altKey || ev.ctrlKey || ev.metaKey || ev.shiftKey) return;
    if (ev.target instanceof HTMLInputElement || $('app').hidden) return;
    ev.preventDefault();
    if (ev.repeat) return;
    if (choice) choose(choice);
    else undo();
  });

  // A closed or reloaded tab gives its leases back (a lease would otherwise keep the query
  // from everyone, this labeler included, until it runs out).
  window.addEventListener('pagehide', () => {
    if (!token) return;
    sendPendingNow();
    for (const id of held) {
      api('POST', '/api/release', {query_id: id}, {keepalive: true}).catch(() => {});
    }
  });

  async function start() {
    if (!token) {
      signOut('');
      return;
    }
    const t = token;
    await Promise.all([...held].map((id) => release(id)));
    try {
      await signIn(t);
    } catch (e) {
      signOut(`Sign-in failed: ${e}`);
    }
  }

  if (UNDO_S > 0) {
    $('undo-seconds').textContent = String(UNDO_S);
    $('undo-hint').hidden = false;
  }
  start();
})();
