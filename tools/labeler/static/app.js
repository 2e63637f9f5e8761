// The web labeler's page: sign in with a token, then compare pairs of clips.
//
// Every request carries the token in an Authorization header; tools/labeler/serve.py
// forwards it to the run's LabelingService (and TrainerService, for the run's progress) as
// the call's bearer token. The cycle is the API's: LeaseQuery (a long poll while there is
// nothing to label) -> GetClip twice (once, for a query's side-by-side composite where the
// run renders them) -> SubmitLabel with a fresh request id, retried with the same id after a
// network failure.
// The API cannot withdraw a label, so undo happens before it is sent: a label waits on the
// page for serve.py's --undo-seconds (its lease still held) while the next pair is shown.
// Labels to send wait in an outbox kept in sessionStorage, so that one given just before a
// reload is sent (with its request id) and counted after it.
'use strict';

(() => {
  const TOKEN_KEY = 'prefdist.labeler.token';
  const COUNT_KEY = 'prefdist.labeler.session-labels';
  const TIMES_KEY = 'prefdist.labeler.label-times';
  const HELD_KEY = 'prefdist.labeler.held';
  const OUTBOX_KEY = 'prefdist.labeler.outbox';
  const SEEN_KEY = 'prefdist.labeler.instructions-seen';
  const SPEED_KEY = 'prefdist.labeler.speed';
  const LEASE_WAIT_S = 20;
  const STATS_EVERY_MS = 2000;
  const ERROR_SHOWN_MS = 15000;
  const MAX_TRIES = 8; // a failing call is tried this often, backing off, then the page stops
  const ARM_MAX_MS = 3000; // answers count once the pair has played through, or after this
  const SPEEDS = [0.25, 0.5, 1, 2];
  const KEYS = {ArrowLeft: 'left', ArrowRight: 'right', ArrowUp: 'tie', ArrowDown: 'incomparable'};
  const NAMES = {
    left: 'left is better', right: 'right is better', tie: 'about the same', incomparable: "can't tell",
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
  const speedButtons = [...document.querySelectorAll('#speeds button')];
  const body = document.body;

  const load = (key, fallback) => {
    try {
      return JSON.parse(sessionStorage.getItem(key)) ?? fallback;
    } catch (_) {
      return fallback;
    }
  };
  const store = (key, value) => sessionStorage.setItem(key, JSON.stringify(value));

  let token = sessionStorage.getItem(TOKEN_KEY);
  let me = null; // {labeler_id, role}
  let generation = 0; // bumped at sign-in and sign-out: loops of an older one stop
  let turn = 0; // bumped by an undo, which takes the screen back: label loops of an older one stop
  let current = null; // {query, urls, expiresAt}
  let pending = null; // the label waiting out its undo window: {pair, choice, id, gen, deadline, timer}
  let leaseAbort = null;
  let statsTimer = null;
  let loops = 0;
  let armed = false; // whether answers to the pair on screen count yet
  let armTimer = null;
  let paused = false;
  let speed = SPEEDS.includes(Number(localStorage.getItem(SPEED_KEY)))
    ? Number(localStorage.getItem(SPEED_KEY)) : 1;
  let lastStats = null; // /api/stats
  let lastRun = null; // /api/run, or null where the run has no TrainerService
  let runKnown = true; // false once /api/run answers UNIMPLEMENTED
  let finished = false;
  let sessionLabels = Number(sessionStorage.getItem(COUNT_KEY) || 0);
  let labelTimes = load(TIMES_KEY, []); // when this tab's labels were stored (ms), for "this hour"
  // Queries this tab holds a lease on, released when the tab goes away or reloads.
  const held = new Set(load(HELD_KEY, []));
  // Labels given and not yet known to be stored: [{query_id, choice, request_id}].
  let outbox = load(OUTBOX_KEY, []);
  let flushing = null;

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
  const backoff = (n) => Math.min(1000 * 2 ** Math.max(0, n - 1), 30000);
  const fmt = (n) => Number(n).toLocaleString('en-US');

  async function api(method, path, payload, opts = {}) {
    const headers = {Authorization: `Bearer ${opts.token || token}`};
    const init = {method, headers, cache: 'no-store', signal: opts.signal, keepalive: !!opts.keepalive};
    if (payload !== undefined) {
      headers['Content-Type'] = 'application/json';
      init.body = JSON.stringify(payload);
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

  // What a labeler is told about a failed call: plain words. The service's code and message
  // go to the Details panel.
  function plain(e) {
    switch (e && e.code) {
      case 'NETWORK': return "Can't reach the labeling server: check your connection";
      case 'UNAVAILABLE': return "The run isn't answering (it may have stopped or be restarting)";
      case 'DEADLINE_EXCEEDED': return 'The run is slow to answer';
      case 'RESOURCE_EXHAUSTED': return 'The run is busy';
      case 'NOT_FOUND': return 'A clip of this pair is missing';
      case 'DATA_LOSS': return 'A clip of this pair arrived damaged';
      case 'MEDIA_ERROR': return "A clip of this pair can't be played in this browser";
      case 'NO_CLIP': return 'A clip of this pair is not ready';
      case 'FAILED_PRECONDITION': return 'Another labeler has this pair now';
      case 'ALREADY_EXISTS': return 'This pair already has its answer';
      case 'UNAUTHENTICATED': return 'Your token is no longer accepted';
      case 'PERMISSION_DENIED': return "Your token can't label this run";
      default: return 'Something went wrong';
    }
  }

  function logTech(text) {
    const li = document.createElement('li');
    li.textContent = `${new Date().toLocaleTimeString()} ${text}`;
    const log = $('tech-log');
    log.prepend(li);
    while (log.children.length > 30) log.lastChild.remove();
  }

  // -- what is shown ----------------------------------------------------------------------
  function setState(state) {
    body.dataset.state = state;
    $('waiting').hidden = state !== 'waiting';
    $('pair').hidden = !['loading', 'ready', 'submitting'].includes(state);
    $('pair').style.opacity = state === 'loading' ? '0.4' : '';
    enableButtons();
  }

  function enableButtons() {
    const on = body.dataset.state === 'ready' && armed;
    for (const b of buttons) b.disabled = !on;
    for (const id of ['play-pause', 'step-back', 'step-forward', 'scrubber']) {
      $(id).disabled = body.dataset.state !== 'ready';
    }
  }

  let messageTimer = null;
  function showMessage(text, kind = '') {
    const m = $('message');
    m.textContent = text;
    m.title = text;
    m.className = kind;
    m.hidden = false;
    clearTimeout(messageTimer);
    if (kind !== 'warn') messageTimer = setTimeout(() => { m.hidden = true; }, 5000);
  }

  let errorTimer = null;
  function showError(text, e, queryId) {
    const el = $('error');
    el.textContent = text;
    el.title = text;
    el.hidden = false;
    if (e) logTech(`${queryId ? `query ${queryId}: ` : ''}${text} — ${e}`);
    clearTimeout(errorTimer);
    errorTimer = setTimeout(() => { el.hidden = true; }, ERROR_SHOWN_MS);
  }

  // Why there is nothing to label, in words, on the waiting screen: `reason` is one of
  // rendering, busy, others (benign: the page keeps asking), unreachable, norender
  // (it retries a bounded number of times) or finished (it stops).
  function showWait(reason, title, text, retry = false) {
    body.dataset.wait = reason;
    $('waiting-title').firstElementChild.textContent = title;
    $('waiting-text').textContent = text;
    $('retry').hidden = !retry;
  }

  const runFinished = () => !!lastRun && (lastRun.phase === 'finished'
    || (lastRun.total_steps > 0 && lastRun.env_steps >= lastRun.total_steps));

  function explainWait() {
    if (body.dataset.state !== 'waiting' || ['unreachable', 'norender', 'finished'].includes(body.dataset.wait)) return;
    const s = lastStats;
    const mine = s && (s.labelers || []).find((l) => me && l.labeler_id === me.labeler_id);
    const others = s ? s.leased - (mine ? mine.leased : 0) : 0; // ours: answers in their undo window
    if (s && !s.available && s.pending > s.leased) {
      const n = s.pending - s.leased;
      showWait('rendering', `${n} ${n === 1 ? 'pair is' : 'pairs are'} being made into videos`,
        'They appear here by themselves in a moment.');
    } else if (s && !s.available && others > 0) {
      showWait('others', 'Every waiting pair is with another labeler right now',
        'If one is given back or runs out of time, it comes here by itself.');
    } else {
      const run = lastRun && lastRun.phase === 'training'
        ? ` (it is at ${fmt(lastRun.env_steps)} of ${fmt(lastRun.total_steps)} steps)` : '';
      const first = lastRun && lastRun.phase === 'pretraining';
      showWait('busy', first ? 'The agent is recording its first clips' : 'The agent is busy practising',
        `New pairs appear here by themselves as soon as it has behaviour to show you${run}; `
        + 'keep this page open.');
    }
  }

  function showFinished() {
    finished = true;
    if (leaseAbort) leaseAbort.abort();
    clearTimeout(statsTimer);
    clearCurrent();
    setState('waiting');
    showWait('finished', 'This run has finished — thank you!',
      `You gave ${sessionLabels} ${sessionLabels === 1 ? 'label' : 'labels'} this session. `
      + 'There is nothing more to label here; you can close this tab.');
  }

  function showTask(task) {
    $('task-name').textContent = task && task.name ? `— ${task.name}` : '';
    // The task's own guide is the last paragraph (prefdist.envs.instructions): it defines
    // "better" for this task, so it comes first; the general text folds away.
    const paragraphs = ((task && task.instructions) || '').split(/\n\s*\n/).filter((p) => p.trim());
    const criterion = paragraphs.pop() || 'The run gives no instructions: pick the clip in which better things happen.';
    $('criterion-text').textContent = criterion;
    $('task-text').textContent = paragraphs.join('\n\n');
    $('instructions').hidden = !paragraphs.length;
  }

  function showProgress() {
    const s = lastStats;
    const run = lastRun;
    let main = '';
    let detail = '';
    if (run && run.phase === 'pretraining' && run.initial_labels > 0) {
      main = `${fmt(Math.min(run.labels_answered, run.initial_labels))} / ${fmt(run.initial_labels)} until training starts`;
    } else if (run && runFinished()) {
      main = 'Run finished';
    } else if (run && run.phase === 'training') {
      main = 'Training';
    } else if (s) {
      main = `${fmt(s.labeled)} ${s.labeled === 1 ? 'label' : 'labels'} so far`;
    }
    if (run && run.phase) {
      const n = run.labels_answered;
      detail = `Run: ${fmt(run.env_steps)} / ${fmt(run.total_steps)} steps · `
        + `${fmt(n)} ${n === 1 ? 'label' : 'labels'} so far · next target ${fmt(run.next_label_target)}`;
    }
    $('progress-main').textContent = main;
    $('run-progress').textContent = detail;
    $('session-count').textContent = String(sessionLabels);
    const hour = Date.now() - 3600 * 1000;
    labelTimes = labelTimes.filter((t) => t > hour);
    $('hour-count').textContent = String(labelTimes.length);
    if (s) {
      const mine = (s.labelers || []).find((l) => me && l.labeler_id === me.labeler_id);
      $('my-count').textContent = String(mine ? mine.labels : 0);
    }
  }

  function saveHeld() {
    store(HELD_KEY, [...held]);
  }

  function release(queryId, keepalive = false) {
    held.delete(queryId);
    saveHeld();
    return api('POST', '/api/release', {query_id: queryId}, {keepalive}).catch(() => {});
  }

  function clearCurrent() {
    if (current) for (const url of current.urls) URL.revokeObjectURL(url);
    current = null;
    disarm();
    for (const v of allVideos) {
      v.pause();
      v.removeAttribute('src');
      v.load();
    }
    delete body.dataset.queryId;
    delete body.dataset.layout;
    $('query-id').textContent = '';
  }

  // -- playing the pair in step -----------------------------------------------------------
  // A query with a side-by-side composite is shown with that alone: one video, so that no
  // player can let its halves drift apart (its left half is the query's left clip; the label
  // still names the query's sides). Without one, its two clips play in two videos.
  const sideBySide = (query) => !!query.side_by_side;
  const videosOf = (query) => (sideBySide(query) ? [both] : videos);
  const shownVideos = () => (current ? videosOf(current.query) : []);

  function clipsOf(query) {
    return sideBySide(query) ? [[query.side_by_side, 'side-by-side']]
      : [[query.left, 'left'], [query.right, 'right']];
  }

  // Both start together; the shorter clip holds its last frame until the longer one ends,
  // then both start again. (A composite was rendered holding it: it restarts when it ends.)
  function playBoth() {
    if (!current) return;
    const shown = shownVideos();
    for (const v of shown) {
      v.dataset.ended = '';
      v.playbackRate = speed;
      v.currentTime = 0;
    }
    if (paused) return;
    Promise.all(shown.map((v) => v.play())).catch((e) => {
      if (e.name === 'NotAllowedError') {
        showMessage('Your browser blocked autoplay: click a clip to play both.', 'warn');
      }
    });
  }

  // The pair's shared clock: the longer clip's time (the shorter holds its last frame).
  const length = () => Math.max(0, ...shownVideos().map((v) => v.duration || 0));
  const position = () => {
    const shown = shownVideos();
    if (!shown.length) return 0;
    const longest = shown.reduce((a, v) => ((v.duration || 0) > (a.duration || 0) ? v : a));
    return longest.currentTime;
  };

  function seek(t) {
    for (const v of shownVideos()) {
      const end = v.duration || 0;
      v.currentTime = Math.min(t, end);
      v.dataset.ended = t >= end ? '1' : '';
    }
    $('scrubber').value = String(t);
  }

  function showPaused(p) {
    paused = p;
    $('play-pause').lastChild.textContent = paused ? ' Play' : ' Pause';
    body.dataset.paused = paused ? '1' : '';
  }

  function setPaused(p) {
    showPaused(p);
    const shown = shownVideos();
    if (paused) {
      for (const v of shown) v.pause();
      return;
    }
    const t = position();
    const going = shown.filter((v) => t < (v.duration || 0) - 0.01);
    if (!going.length) {
      playBoth();
      return;
    }
    seek(t); // the shorter one holds its last frame if t is past its end
    for (const v of going) v.play().catch(() => {});
  }

  function step(dir) {
    if (!current || body.dataset.state !== 'ready') return;
    setPaused(true);
    const clip = sideBySide(current.query) ? current.query.side_by_side : current.query.right;
    const fps = clip.fps || current.query.left.fps || 30;
    seek(Math.max(0, Math.min(length(), position() + dir / fps)));
  }

  function setSpeed(s) {
    speed = s;
    localStorage.setItem(SPEED_KEY, String(s));
    body.dataset.speed = String(s);
    for (const b of speedButtons) b.classList.toggle('on', Number(b.dataset.speed) === s);
    // Both at once, from the same point: neither runs ahead of the other.
    const t = position();
    for (const v of allVideos) {
      v.defaultPlaybackRate = s;
      v.playbackRate = s;
    }
    if (current && !paused && shownVideos().length > 1) seek(t);
  }

  function faster(dir) {
    const i = SPEEDS.indexOf(speed) + dir;
    if (i >= 0 && i < SPEEDS.length) setSpeed(SPEEDS[i]);
  }

  for (const v of allVideos) {
    v.addEventListener('ended', () => {
      v.dataset.ended = '1';
      const shown = shownVideos();
      if (!paused && shown.includes(v) && shown.every((x) => x.dataset.ended === '1')) {
        loops += 1;
        body.dataset.loops = String(loops);
        arm(); // played through once
        playBoth();
      }
    });
    v.addEventListener('loadedmetadata', () => { $('scrubber').max = String(length() || 1); });
    v.addEventListener('click', () => { if (current) setPaused(!paused); });
  }

  function tick() {
    if (current && body.dataset.state === 'ready' && document.activeElement !== $('scrubber')) {
      $('scrubber').value = String(position());
    }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);

  $('scrubber').addEventListener('input', () => {
    if (!current) return;
    if (!paused) setPaused(true);
    seek(Number($('scrubber').value));
  });
  $('play-pause').addEventListener('click', () => setPaused(!paused));
  $('step-back').addEventListener('click', () => step(-1));
  $('step-forward').addEventListener('click', () => step(1));
  for (const b of speedButtons) b.addEventListener('click', () => setSpeed(Number(b.dataset.speed)));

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

  // -- answers count once the pair has been seen -------------------------------------------
  function arm() {
    if (armed || !current) return;
    clearTimeout(armTimer);
    armed = true;
    body.dataset.armed = '1';
    for (const b of buttons) b.classList.remove('chosen');
    enableButtons();
  }

  function disarm() {
    clearTimeout(armTimer);
    armed = false;
    body.dataset.armed = '';
    enableButtons();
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
    disarm();
    const composite = sideBySide(pair.query);
    body.dataset.layout = composite ? 'side-by-side' : 'separate';
    $('left-figure').hidden = composite;
    $('right-figure').hidden = composite;
    $('both-figure').hidden = !composite;
    body.dataset.queryId = pair.query.query_id;
    $('query-id').textContent = pair.query.query_id;
    showTask(pair.query.task);
    setState('loading');
  }

  function loadPair(pair) {
    const {query} = pair;
    if (sideBySide(query)) sizeComposite(query);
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

  function play(pair, stale, seen = false) {
    loops = 0;
    body.dataset.loops = '0';
    showPaused(false);
    $('scrubber').max = String(length() || 1);
    setState('ready');
    playBoth();
    if (seen) arm();
    else armTimer = setTimeout(arm, ARM_MAX_MS);
    if (pair.expiresAt) {
      const ms = Math.max(0, pair.expiresAt * 1000 - Date.now());
      setTimeout(() => {
        if (current === pair && !stale()) {
          showMessage('This pair has been open a while: answer it now, or someone else may get it.', 'warn');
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
        signOut(plain(e), e);
        return false;
      }
      showError(`${plain(e)}: skipped that pair for now.`, e, query.query_id);
      clearCurrent();
      return false;
    }
    if (stale()) return false;
    play(pair, stale);
    return true;
  }

  // Whether a leased query is one this page has answered (waiting out its undo window, or
  // being sent): its old lease ran out and the service offered it again. The new lease
  // keeps it ours until the label arrives; it is never shown twice.
  function answered(r) {
    const id = r.query.query_id;
    if (pending && pending.pair.query.query_id === id) {
      pending.pair.expiresAt = r.lease_expire_time; // renewed
      logTech(`lease renewed for the answered query ${id}`);
      return true;
    }
    return outbox.some((item) => item.query_id === id);
  }

  async function labelLoop(gen) {
    const myTurn = turn;
    const stale = () => gen !== generation || myTurn !== turn;
    let broken = null; // a query that could not be shown: released once the next is leased
    let brokenCount = 0; // in a row, for backing off
    let failures = 0; // failed lease calls in a row
    $('retry').hidden = true;
    try {
      while (!stale()) {
        if (runFinished() && !pending) {
          showFinished();
          return;
        }
        let r;
        const asked = Date.now();
        try {
          leaseAbort = new AbortController();
          // Ask at once first, and long-poll only once the page shows that it is waiting;
          // while holding a broken query, never wait: the next one, if any, comes first.
          const waiting = body.dataset.state === 'waiting' && !failures;
          const wait = !broken && waiting ? LEASE_WAIT_S : 0;
          r = await api('POST', '/api/lease', {wait_s: wait}, {signal: leaseAbort.signal});
        } catch (e) {
          if (stale() || finished) return;
          if (e.name === 'AbortError') continue;
          if (e.code === 'UNAUTHENTICATED' || e.code === 'PERMISSION_DENIED') {
            signOut(plain(e), e);
            return;
          }
          if (e.code === 'UNAVAILABLE' && runFinished()) { // the finished run has gone
            showFinished();
            return;
          }
          failures += 1;
          logTech(`LeaseQuery failed (try ${failures} of ${MAX_TRIES}): ${e}`);
          clearCurrent();
          setState('waiting');
          const norender = e.code === 'FAILED_PRECONDITION';
          const reason = norender ? 'norender' : 'unreachable';
          const title = norender ? "This run can't make videos for people to compare"
            : `${plain(e)}`;
          const what = norender ? "Tell the run's operator (Details below say why)." : '';
          if (failures >= MAX_TRIES) {
            showWait(reason, title, `${what} Stopped trying after ${MAX_TRIES} tries.`, true);
            return;
          }
          const s = Math.round(backoff(failures) / 1000);
          showWait(reason, title, `${what} Trying again in ${s} s (try ${failures + 1} of ${MAX_TRIES})…`);
          await sleep(backoff(failures));
          continue;
        }
        failures = 0;
        if (stale()) {
          if (r.query) release(r.query.query_id);
          return;
        }
        if (outbox.length) flush(gen); // the service answers again: send what waited
        if (r.query && answered(r)) continue;
        if (r.query) {
          held.add(r.query.query_id);
          saveHeld();
        }
        if (broken) {
          release(broken);
          broken = null;
        }
        if (!r.query) {
          const longPoll = body.dataset.state === 'waiting' && !['unreachable', 'norender'].includes(body.dataset.wait);
          if (['unreachable', 'norender'].includes(body.dataset.wait)) body.dataset.wait = '';
          setState('waiting');
          explainWait();
          if (brokenCount) await sleep(backoff(brokenCount)); // after a broken query: not at once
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
        brokenCount += 1;
      }
    } finally {
      // Stopped by an undo, the loop still gives its broken query back (a sign-out has).
      if (broken && held.has(broken)) release(broken);
    }
  }

  // -- sending labels ---------------------------------------------------------------------
  function enqueue(queryId, choice, id) {
    held.delete(queryId); // a release would let someone else lease it before the label lands
    saveHeld();
    outbox.push({query_id: queryId, choice, request_id: id});
    store(OUTBOX_KEY, outbox);
  }

  // Send the outbox's labels in order, each retried with its request id a bounded number of
  // times; one that still gets no answer stays for later (the next lease that works).
  function flush(gen) {
    if (!flushing) {
      flushing = (async () => {
        try {
          while (outbox.length && gen === generation) {
            const outcome = await sendOne(outbox[0], gen);
            if (outcome === 'later' || gen !== generation) return outcome;
            outbox.shift();
            store(OUTBOX_KEY, outbox);
          }
          return 'ok';
        } finally {
          flushing = null;
        }
      })();
    }
    return flushing;
  }

  async function sendOne(item, gen) {
    let result = null;
    for (let attempt = 1; ; attempt += 1) {
      try {
        result = await api('POST', '/api/label', item);
        break;
      } catch (e) {
        if (gen !== generation) return 'later';
        if (e.code === 'UNAUTHENTICATED') {
          signOut(plain(e), e);
          return 'later';
        }
        if (!e.retryable) {
          showError(`${plain(e)}: your answer was not needed.`, e, item.query_id);
          release(item.query_id);
          return 'refused';
        }
        logTech(`SubmitLabel failed (try ${attempt} of ${MAX_TRIES}): ${e}`);
        if (attempt >= MAX_TRIES) {
          showMessage(`${plain(e)}: your answer is kept and will be sent when it answers again.`, 'warn');
          return 'later';
        }
        showMessage(`Saving your answer… (${plain(e).toLowerCase()}; try ${attempt + 1} of ${MAX_TRIES})`, 'warn');
        await sleep(backoff(attempt));
        if (gen !== generation) return 'later';
      }
    }
    sessionLabels += 1;
    sessionStorage.setItem(COUNT_KEY, String(sessionLabels));
    labelTimes.push(Date.now());
    store(TIMES_KEY, labelTimes);
    sessionStorage.setItem(SEEN_KEY, '1');
    showProgress();
    body.dataset.lastLabel = `${item.query_id} ${item.choice}`;
    showMessage(`✓ Saved: ${NAMES[item.choice]}${result.duplicate ? ' (already stored)' : ''}`);
    refreshStats();
    return 'ok';
  }

  function choose(choice) {
    if (!current || body.dataset.state !== 'ready') return;
    const button = buttons.find((b) => b.dataset.choice === choice);
    if (!armed) { // a double tap, or a key pressed before the pair was seen
      $('controls').classList.remove('refused');
      void $('controls').offsetWidth;
      $('controls').classList.add('refused');
      return;
    }
    for (const b of buttons) b.classList.toggle('chosen', b === button);
    $('instructions').open = false; // seen once: the criterion above is what stays in view
    const gen = generation;
    const id = requestId(); // one per label; every retry of it sends the same
    if (UNDO_S > 0) {
      hold(current, choice, id, gen);
      return;
    }
    const query = current.query;
    setState('submitting');
    enqueue(query.query_id, choice, id);
    flush(gen).then(() => {
      if (gen !== generation) return;
      clearCurrent();
      labelLoop(gen);
    });
  }

  // -- undo: a label waits out its window, its pair's clips and lease kept, while the next
  // pair is shown ----------------------------------------------------------------------------
  function hold(pair, choice, id, gen) {
    sendPending(); // only the last label can be undone
    current = null; // its clips stay alive for an undo
    clearCurrent();
    setState('loading');
    pending = {pair, choice, id, gen, deadline: Date.now() + UNDO_S * 1000, timer: null};
    body.dataset.heldQuery = pair.query.query_id;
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
    delete body.dataset.heldQuery;
    return p;
  }

  function sendPending() {
    const p = takePending();
    if (!p) return;
    for (const url of p.pair.urls) URL.revokeObjectURL(url);
    enqueue(p.pair.query.query_id, p.choice, p.id);
    flush(p.gen);
  }

  // The page goes away or signs out: the held label joins the outbox, and the outbox goes
  // now, in one try each that outlives the page. After a reload the page sends the outbox
  // again with the same request ids: the service stores each label once, and the page
  // counts it when the answer comes.
  function sendOutboxNow() {
    const p = takePending();
    if (p) {
      for (const url of p.pair.urls) URL.revokeObjectURL(url);
      enqueue(p.pair.query.query_id, p.choice, p.id);
    }
    for (const item of outbox) {
      api('POST', '/api/label', item, {keepalive: true}).catch(() => {});
    }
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
    showMessage(`Undone (${NAMES[p.choice]}): choose again.`);
    try {
      await loadPair(p.pair);
    } catch (e) {
      if (stale()) return;
      showError(`${plain(e)}: skipped that pair for now.`, e, p.pair.query.query_id);
      clearCurrent();
      release(p.pair.query.query_id);
      labelLoop(gen);
      return;
    }
    if (!stale()) play(p.pair, stale, true);
  }

  // -- progress -----------------------------------------------------------------------------
  async function refreshStats() {
    if (!token || !me) return;
    const [stats, run] = await Promise.allSettled([
      api('GET', '/api/stats'),
      runKnown ? api('GET', '/api/run') : Promise.resolve(null),
    ]);
    if (stats.status === 'fulfilled') lastStats = stats.value;
    else if (stats.reason.code === 'UNAUTHENTICATED') signOut(plain(stats.reason), stats.reason);
    if (run.status === 'fulfilled') lastRun = run.value;
    else if (['UNIMPLEMENTED', 'NOT_FOUND'].includes(run.reason.code)) runKnown = false;
    // Anything else shows up in the labeling cycle too; counts just go stale meanwhile.
    if (!token) return;
    showProgress();
    if (runFinished() && !current && !pending && !finished && body.dataset.state === 'waiting') showFinished();
    else explainWait();
  }

  function statsLoop(gen) {
    if (gen !== generation || finished) return;
    refreshStats().finally(() => {
      if (gen === generation && !finished) statsTimer = setTimeout(() => statsLoop(gen), STATS_EVERY_MS);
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
    finished = false;
    sessionStorage.setItem(TOKEN_KEY, t);
    generation += 1;
    $('who').textContent = `Signed in as ${who.labeler_id}`;
    $('team-link').hidden = who.role !== 'admin';
    $('signin').hidden = true;
    $('account').hidden = false;
    $('progress').hidden = false;
    $('app').hidden = false;
    $('signin-error').hidden = true;
    $('instructions').open = sessionStorage.getItem(SEEN_KEY) !== '1';
    showProgress();
    setState('loading');
    $('pair').hidden = true;
    if (outbox.length) flush(generation); // labels given before a reload
    statsLoop(generation);
    labelLoop(generation);
  }

  function signInError(e) {
    if (e.code === 'PERMISSION_DENIED' && /oracle-role/.test(e.message)) {
      return "That is an oracle-role token, for programs: sign in with a labeler token.";
    }
    if (e.code === 'UNAUTHENTICATED') {
      return "This run doesn't accept that token: check that you pasted all of it, "
        + 'or ask for a new one.';
    }
    return `${plain(e)}. Try again in a moment.`;
  }

  function signOut(why, e) {
    sendOutboxNow();
    outbox = [];
    sessionStorage.removeItem(OUTBOX_KEY);
    generation += 1;
    if (leaseAbort) leaseAbort.abort();
    clearTimeout(statsTimer);
    for (const id of [...held]) release(id);
    clearCurrent();
    token = null;
    me = null;
    sessionStorage.removeItem(TOKEN_KEY);
    sessionLabels = 0; // a new sign-in is a new session (a reload is not)
    labelTimes = [];
    for (const key of [COUNT_KEY, TIMES_KEY, SEEN_KEY]) sessionStorage.removeItem(key);
    setState('signin');
    $('app').hidden = true;
    $('account').hidden = true;
    $('progress').hidden = true;
    $('signin').hidden = false;
    const err = $('signin-error');
    err.textContent = why || '';
    err.dataset.detail = e ? String(e) : '';
    err.title = e ? String(e) : '';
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
      err.textContent = signInError(e);
      err.dataset.detail = String(e);
      err.title = String(e);
      err.hidden = false;
    } finally {
      $('signin-button').disabled = false;
    }
  });
  $('signout').addEventListener('click', () => signOut(''));
  $('retry').addEventListener('click', () => {
    body.dataset.wait = '';
    labelLoop(generation);
  });

  for (const b of buttons) b.addEventListener('click', () => choose(b.dataset.choice));
  $('undo-button').addEventListener('click', undo);
  document.addEventListener('keydown', (ev) => {
    if (ev.altKey || ev.ctrlKey || ev.metaKey || ev.target instanceof HTMLInputElement && ev.target.type !== 'range') return;
    if ($('app').hidden) return;
    const choice = KEYS[ev.key];
    const actions = {
      ' ': () => setPaused(!paused),
      ',': () => step(-1),
      '.': () => step(1),
      '[': () => faster(-1),
      ']': () => faster(1),
    };
    if (choice && !ev.shiftKey) {
      ev.preventDefault();
      if (!ev.repeat) choose(choice);
    } else if (ev.key === 'Backspace' && UNDO_S > 0 && !ev.shiftKey) {
      ev.preventDefault();
      if (!ev.repeat) undo();
    } else if (actions[ev.key]) {
      ev.preventDefault();
      if (ev.target instanceof HTMLButtonElement) ev.target.blur();
      actions[ev.key]();
    }
  });

  // A closed or reloaded tab gives its leases back (a lease would otherwise keep the query
  // from everyone, this labeler included, until it runs out).
  window.addEventListener('pagehide', () => {
    if (!token) return;
    sendOutboxNow();
    for (const id of held) {
      api('POST', '/api/release', {query_id: id}, {keepalive: true}).catch(() => {});
    }
  });

  async function start() {
    setSpeed(speed);
    if (!token) {
      signOut('');
      return;
    }
    const t = token;
    await Promise.all([...held].map((id) => release(id)));
    try {
      await signIn(t);
    } catch (e) {
      signOut(signInError(e), e);
    }
  }

  if (UNDO_S > 0) {
    $('undo-seconds').textContent = String(UNDO_S);
    $('undo-hint').hidden = false;
  }
  start();
})();
