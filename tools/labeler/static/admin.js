// The team view: for the run's operator (an admin-role token). Who labels, how much, how fast
// and how often they agree; the run's progress as plots; a clip of the agent's latest
// behaviour. Everything comes from tools/labeler/serve.py, which forwards each request to the
// run's LabelingService or TrainerService with the token as the call's bearer token.
'use strict';

(() => {
  const TOKEN_KEY = 'prefdist.labeler.token'; // shared with the labelling page (this tab only)
  const TEAM_EVERY_MS = 3000;
  const HISTORY_EVERY_MS = 5000;
  const CLIP_EVERY_MS = 10000;
  const SVG = 'http://www.w3.org/2000/svg';
  // Served for one of several runs: its API is under /run/NAME (see serve.py).
  const BASE = (location.pathname.match(/^\/run\/[^/]+/) || [''])[0];
  const $ = (id) => document.getElementById(id);

  let token = sessionStorage.getItem(TOKEN_KEY);
  let generation = 0;
  let clipId = null;
  let clipUrl = null;

  class ApiError extends Error {
    constructor(status, code, message) {
      super(message);
      this.status = status;
      this.code = code;
    }
  }

  async function api(path, opts = {}) {
    let resp;
    try {
      resp = await fetch(BASE + path, {headers: {Authorization: `Bearer ${opts.token || token}`},
        cache: 'no-store'});
    } catch (e) {
      throw new ApiError(0, 'NETWORK', `no answer from the labeler server (${e.message})`);
    }
    if (!resp.ok) {
      let code = `HTTP_${resp.status}`;
      let message = resp.statusText;
      try {
        const body = await resp.json();
        code = body.error.code;
        message = body.error.message;
      } catch (e) { /* not our JSON */ }
      throw new ApiError(resp.status, code, message);
    }
    return opts.blob ? resp.blob() : resp.json();
  }

  const fmt = (x, digits = 0) => (x === null || x === undefined ? '–' : Number(x).toFixed(digits));
  const pct = (x) => (x === null || x === undefined ? '–' : `${Math.round(100 * x)}%`);

  function ago(t) {
    if (!t) return '–';
    const s = Math.max(0, Date.now() / 1000 - t);
    if (s < 60) return `${Math.round(s)} s ago`;
    if (s < 3600) return `${Math.round(s / 60)} min ago`;
    if (s < 86400) return `${(s / 3600).toFixed(1)} h ago`;
    return new Date(t * 1000).toLocaleString();
  }

  function showError(e) {
    if (e && e.code === 'UNAUTHENTICATED') {
      signOut(`Signed out: ${e.message}`);
      return;
    }
    const box = $('error');
    box.textContent = e ? String(e.message || e) : '';
    box.hidden = !e;
  }

  // -- the team --------------------------------------------------------------------------
  function cell(row, cls, text, title) {
    const td = document.createElement('td');
    td.className = cls;
    td.textContent = text;
    if (title) td.title = title;
    row.appendChild(td);
  }

  function showTeam(t) {
    $('labeled').textContent = t.labeled;
    $('pending').textContent = t.pending;
    $('leased').textContent = t.leased;
    $('rate').textContent = fmt(60 * t.labels_per_second, 1);
    $('per-query').textContent = t.labels_per_query;
    $('agreement').textContent = pct(t.agreement);
    $('updated').textContent = `updated ${new Date().toLocaleTimeString()}`;
    const body = $('team').tBodies[0];
    body.replaceChildren();
    const now = Date.now() / 1000;
    for (const x of [...t.labelers].sort((a, b) => b.labels - a.labels)) {
      const row = document.createElement('tr');
      row.dataset.labeler = x.labeler_id;
      cell(row, 'name', x.labeler_id);
      cell(row, 'labels', String(x.labels));
      cell(row, 'rate', x.labels ? fmt(x.labels_per_hour) : '–');
      cell(row, 'leased', String(x.leased));
      cell(row, x.last_label_time && now - x.last_label_time > 600 ? 'last idle' : 'last',
        ago(x.last_label_time), x.last_label_time ? new Date(x.last_label_time * 1000).toString() : '');
      cell(row, 'agreement', x.agreement === null ? '–' : `${pct(x.agreement)} of ${x.compared}`,
        `${x.compared} comparisons with other labellers on the same pairs`);
      body.appendChild(row);
    }
    $('team-empty').hidden = t.labelers.length > 0;
  }

  // -- plots -----------------------------------------------------------------------------
  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }

  // Round tick steps: 1, 2 or 5 times a power of ten, about `count` of them over [lo, hi].
  // Returns the ticks, from the first at or below lo to the first at or above hi.
  function niceTicks(lo, hi, count = 5) {
    const raw = (hi - lo) / count;
    const p = 10 ** Math.floor(Math.log10(raw));
    const step = [1, 2, 5, 10].map((f) => f * p).find((s) => s >= raw * (1 - 1e-9));
    const first = Math.floor(lo / step + 1e-9);
    const last = Math.ceil(hi / step - 1e-9);
    const ticks = [];
    for (let i = first; i <= last; i++) ticks.push(i * step);
    return {ticks, step};
  }

  // Labels for values `step` apart, with as many decimals as the step needs (and more while
  // two labels would read alike); in thousands (k) or millions (M) where no value but 0 is
  // smaller and the step is not below a thousandth of the unit.
  function tickLabels(values, step) {
    const small = Math.min(...values.filter((v) => v !== 0).map(Math.abs));
    const [unit, suffix] = [[1e6, 'M'], [1e3, 'k'], [1, '']].find(
      ([u]) => u === 1 || (small >= u && step * 1000 >= u));
    let digits = Math.max(0, Math.ceil(-Math.log10(step / unit) - 1e-9));
    const label = (v) => {
      const t = (v / unit).toFixed(digits);
      if (Number(t) === 0) return suffix ? '0' : t.replace(/^-/, '');
      return t + suffix;
    };
    while (digits < 12 && new Set(values.map(label)).size < new Set(values).size) digits++;
    return values.map(label);
  }

  // A line plot of points [{x, y}] (y null: no figure then, skipped) into the <svg>: y from
  // the round tick below the lowest point to the one above the highest, x over the points.
  function plot(svg, points, xLabel) {
    const W = svg.clientWidth || 280;
    const H = svg.clientHeight || 190;
    const m = {l: 38, r: 8, t: 9, b: 22};
    svg.setAttribute('viewBox', `0 0 ${W} ${H}`);
    svg.replaceChildren();
    const pts = points.filter((p) => p.y !== null && Number.isFinite(p.y));
    svg.dataset.points = String(pts.length);
    if (!pts.length) {
      el('text', {x: W / 2, y: H / 2, 'text-anchor': 'middle'}, svg).textContent = 'no figures yet';
      return;
    }
    let [x0, x1] = [Math.min(...pts.map((p) => p.x)), Math.max(...pts.map((p) => p.x))];
    let [y0, y1] = [Math.min(...pts.map((p) => p.y)), Math.max(...pts.map((p) => p.y))];
    if (x1 === x0) x1 = x0 + 1;
    if (y1 === y0) {
      const pad = Math.abs(y0) / 100 || 0.5;
      [y0, y1] = [y0 - pad, y1 + pad];
    }
    const {ticks, step} = niceTicks(y0, y1);
    [y0, y1] = [ticks[0], ticks[ticks.length - 1]];
    const Y = (y) => H - m.b - ((y - y0) / (y1 - y0)) * (H - m.t - m.b);
    // The y labels first, so that the left margin fits the widest.
    const yTexts = tickLabels(ticks, step).map((text, i) => {
      const t = el('text', {class: 'tick y', y: Y(ticks[i]) + 3, 'text-anchor': 'end'}, svg);
      t.textContent = text;
      return t;
    });
    m.l = Math.max(m.l, 8 + Math.max(...yTexts.map((t) => t.getComputedTextLength())));
    const X = (x) => m.l + ((x - x0) / (x1 - x0)) * (W - m.l - m.r);
    yTexts.forEach((t, i) => {
      t.setAttribute('x', m.l - 4);
      svg.insertBefore(el('line', {class: 'grid', x1: m.l, x2: W - m.r, y1: Y(ticks[i]),
        y2: Y(ticks[i])}), svg.firstChild);
    });
    el('line', {class: 'axis', x1: m.l, x2: W - m.r, y1: H - m.b, y2: H - m.b}, svg);
    const [left, right] = tickLabels([x0, x1], niceTicks(x0, x1, 10).step);
    el('text', {class: 'tick x', x: m.l, y: H - 6}, svg).textContent = left;
    el('text', {class: 'tick x', x: W - m.r, y: H - 6, 'text-anchor': 'end'}, svg).textContent = right;
    el('text', {class: 'xlabel', x: (m.l + W - m.r) / 2, y: H - 6, 'text-anchor': 'middle'}, svg)
      .textContent = xLabel;
    el('polyline', {class: 'line', points: pts.map((p) => `${X(p.x).toFixed(1)},${Y(p.y).toFixed(1)}`).join(' ')}, svg);
    const last = pts[pts.length - 1];
    el('circle', {class: 'dot', cx: X(last.x), cy: Y(last.y), r: 2.5}, svg);
  }

  function showHistory(h, team) {
    $('plots-note').hidden = !h.unavailable;
    $('plots-note').textContent = h.unavailable || '';
    $('run-info').textContent = h.task ? `${h.task} · ${h.feedback} feedback · ${h.points.length} updates` : '';
    const pts = h.points;
    // Labels over time (minutes since the first point), with the live count as the last point.
    const t0 = pts.length ? pts[0].time : Date.now() / 1000;
    const labels = pts.map((p) => ({x: (p.time - t0) / 60, y: p.labels_answered}));
    if (team && pts.length) labels.push({x: (Date.now() / 1000 - t0) / 60, y: team.labeled});
    plot($('plot-labels'), labels, 'minutes');
    const bySteps = (key) => pts.map((p) => ({x: p.env_steps, y: p[key]}));
    plot($('plot-accuracy'), bySteps('heldout_accuracy'), 'env steps');
    plot($('plot-reward'), bySteps('predicted_reward_mean'), 'env steps');
    // The true return is the hidden reward labellers never see; on an oracle run it is what
    // the labels are judged by; on a human run, only a rough guide where the task has one.
    plot($('plot-true'), bySteps('true_return'), 'env steps');
  }

  // -- the agent's latest behaviour ------------------------------------------------------
  async function refreshClip(gen) {
    let r;
    try {
      r = await api('/api/policy_clip');
    } catch (e) {
      if (gen !== generation) return;
      if (e.code === 'NOT_FOUND' || e.code === 'FAILED_PRECONDITION') {
        $('clip-caption').textContent = e.message.replace(/^GetPolicyClip: /, '');
        return;
      }
      throw e;
    }
    if (gen !== generation || r.clip.clip_id === clipId) return;
    const blob = await api(`/api/clip/${encodeURIComponent(r.clip.clip_id)}`, {blob: true});
    if (gen !== generation) return;
    const video = $('policy-video');
    if (clipUrl) URL.revokeObjectURL(clipUrl);
    clipUrl = URL.createObjectURL(blob);
    clipId = r.clip.clip_id;
    video.dataset.clipId = clipId;
    video.src = clipUrl;
    video.play().catch(() => {});
    $('clip-caption').textContent = `Newest rendered clip of the agent (query offered ${ago(r.create_time)}; ` +
      `${r.clip.steps} steps). It changes as the policy trains.`;
  }

  // -- loops -----------------------------------------------------------------------------
  let lastTeam = null;
  let lastHistory = null;

  async function every(ms, gen, fn) {
    while (gen === generation) {
      try {
        await fn(gen);
        showError(null);
      } catch (e) {
        if (gen === generation) showError(e);
      }
      await new Promise((resolve) => setTimeout(resolve, ms));
    }
  }

  function start(who) {
    const gen = ++generation;
    document.body.dataset.state = 'ready';
    $('signin').hidden = true;
    $('app').hidden = false;
    $('signout').hidden = false;
    $('who').textContent = `Signed in as ${who.labeler_id} (admin)`;
    every(TEAM_EVERY_MS, gen, async () => {
      const t = await api('/api/admin/team');
      if (gen !== generation) return;
      lastTeam = t;
      showTeam(t);
      if (lastHistory) showHistory(lastHistory, t); // the live label count, plotted
    });
    every(HISTORY_EVERY_MS, gen, async () => {
      const h = await api('/api/admin/history');
      if (gen !== generation) return;
      lastHistory = h;
      showHistory(h, lastTeam);
    });
    every(CLIP_EVERY_MS, gen, refreshClip);
  }

  async function signIn(t) {
    const err = $('signin-error');
    err.hidden = true;
    try {
      const who = await api('/api/identity', {token: t});
      if (who.role !== 'admin') {
        throw new ApiError(403, 'PERMISSION_DENIED',
          `${who.labeler_id} has the ${who.role} role: this page needs an admin token`);
      }
      token = t;
      sessionStorage.setItem(TOKEN_KEY, t);
      start(who);
    } catch (e) {
      err.textContent = e.message;
      err.hidden = false;
      document.body.dataset.state = 'signin';
    }
  }

  function signOut(message) {
    generation++;
    token = null;
    sessionStorage.removeItem(TOKEN_KEY);
    document.body.dataset.state = 'signin';
    $('app').hidden = true;
    $('signin').hidden = false;
    $('signout').hidden = true;
    $('who').textContent = '';
    const err = $('signin-error');
    err.textContent = message || '';
    err.hidden = !message;
  }

  $('signin-form').addEventListener('submit', (e) => {
    e.preventDefault();
    signIn($('token').value.trim());
  });
  $('signout').addEventListener('click', () => signOut());
  if (BASE) {
    $('run-name').textContent = `· ${decodeURIComponent(BASE.slice(5))}`;
    $('runs-link').hidden = false;
  }
  // The plots are drawn to their <svg>'s size: again when the window changes.
  window.addEventListener('resize', () => lastHistory && showHistory(lastHistory, lastTeam));
  if (token) signIn(token);
})();
