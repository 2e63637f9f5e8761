// The run picker of a labeler serving several runs (serve.py with several --target): lists
// them with what each has to label, sends the labeller to the one that most needs labels
// (serve.py's "suggested"), or lets them pick. Each run's page is /run/NAME/.
'use strict';

(() => {
  const TOKEN_KEY = 'prefdist.labeler.token'; // the labelling page's: signed in there too
  const $ = (id) => document.getElementById(id);
  let token = sessionStorage.getItem(TOKEN_KEY);
  let suggested = null;
  const runUrl = (name) => `/run/${encodeURIComponent(name)}/`;

  async function runs(t) {
    const resp = await fetch('/api/runs', {headers: {Authorization: `Bearer ${t}`}, cache: 'no-store'});
    const body = await resp.json();
    if (!resp.ok) throw new Error(body.error ? body.error.message : resp.statusText);
    return body;
  }

  function link(href, text) {
    const a = document.createElement('a');
    a.href = href;
    a.textContent = text;
    return a;
  }

  function show(r) {
    const body = $('runs').tBodies[0];
    body.replaceChildren();
    for (const run of r.runs) {
      const row = document.createElement('tr');
      row.dataset.run = run.name;
      const cells = run.error
        ? [run.name, run.error.code === 'UNAUTHENTICATED' ? 'your token is not valid here' : run.error.message]
        : [run.name, run.task || '–', run.phase || '–', run.available ?? '–', run.pending, run.labeled, run.mine];
      for (const c of cells) {
        const td = document.createElement('td');
        td.textContent = String(c);
        row.appendChild(td);
      }
      if (run.error) row.cells[1].colSpan = 6;
      const td = document.createElement('td');
      td.append(link(runUrl(run.name), 'Label'), ' · ', link(`${runUrl(run.name)}admin`, 'Team view'));
      row.appendChild(td);
      body.appendChild(row);
    }
    suggested = r.suggested;
    $('go').disabled = !suggested;
    $('go').dataset.run = suggested || '';
    $('suggestion').textContent = suggested ? `→ ${suggested}` : 'no run answered';
  }

  async function signIn(t, go) {
    try {
      const r = await runs(t);
      token = t;
      sessionStorage.setItem(TOKEN_KEY, t);
      $('signin').hidden = true;
      $('app').hidden = false;
      $('signout').hidden = false;
      document.body.dataset.state = 'ready';
      show(r);
      if (go && suggested) location.assign(runUrl(suggested));
    } catch (e) {
      $('signin-error').textContent = e.message;
      $('signin-error').hidden = false;
    }
  }

  $('signin-form').addEventListener('submit', (e) => {
    e.preventDefault();
    signIn($('token').value.trim(), true);
  });
  $('go').addEventListener('click', () => suggested && location.assign(runUrl(suggested)));
  $('signout').addEventListener('click', () => {
    sessionStorage.removeItem(TOKEN_KEY);
    location.reload();
  });
  if (token) signIn(token, false);
  setInterval(() => token && runs(token).then(show).catch(() => {}), 5000);
})();
