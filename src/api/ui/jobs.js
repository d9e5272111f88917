// The jobs page (/ui/ and /ui/jobs): a live list (polled every 2 s) with status, progress
// (stage t of T, epoch, batch, and every other chain's stage), elapsed time, policy/env, error, and cancel/retry buttons
// (the API decides: a read token gets its 403 shown).
'use strict';
(() => {
  const { h } = RC;
  const STATUSES = ['queued', 'running', 'succeeded', 'failed', 'cancelled'];

  function progress(job) {
    const p = job.progress;
    if (job.status === 'succeeded') return h('div', { class: 'bar done', title: 'done' }, h('span', { class: 'fill', data: { pct: 100 } }));
    if (!p || job.status !== 'running') return h('span', { class: 'muted' }, job.status === 'queued' ? 'waiting' : '—');
    const within = p.batches ? p.batch / p.batches : 0;
    const frac = p.stages ? Math.min(1, (p.stage - 1 + within) / p.stages) : 0;
    const fill = h('span', { class: 'fill' });
    fill.style.width = (100 * frac).toFixed(1) + '%';
    const words = [`stage ${p.stage} of ${p.stages}`, `epoch ${p.epoch}`, `batch ${p.batch}/${p.batches}`];
    if (p.chain) words.push(p.chain);
    if (typeof p.loss === 'number') words.push('loss ' + p.loss.toPrecision(3));
    // The chains fitted beside the one above (baselines, NR-I), each at its own stage.
    const others = Object.entries(p.chains || {}).filter(([name]) => name !== p.chain);
    const chains = others.map(([name, c]) => `${name} ${c.stage}/${c.stages}`);
    return h('div', { class: 'progress', data: { stage: p.stage, stages: p.stages, epoch: p.epoch, batch: p.batch, chains: others.map(([name]) => name).join(' ') } },
      h('div', { class: 'bar' }, fill), h('small', {}, words.join(' · ')),
      chains.length ? h('small', { class: 'chains muted' }, 'also ' + chains.join(' · ')) : null);
  }

  function elapsed(job) {
    if (!job.started_at) return '—';
    const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
    return RC.duration(end - Date.parse(job.started_at));
  }

  function actions(job, report) {
    const act = async (verb, label) => {
      try {
        const j = await RC.api(`/jobs/${encodeURIComponent(job.id)}/${verb}`, { method: 'POST' });
        // A running job asked to stop is still running until its next step checks.
        const now = j.status === 'running' && j.cancel_requested ? 'cancel requested; it stops at its next step' : j.status;
        report('ok', `${label}: job ${RC.shortId(job.id)} → ${now}` + (j.id !== job.id ? ` (new job ${RC.shortId(j.id)})` : ''));
      } catch (e) {
        report('error', `${label} ${RC.shortId(job.id)} refused: ${e.message}`);
      }
    };
    const out = [];
    if (job.status === 'queued' || job.status === 'running') {
      out.push(h('button', { type: 'button', class: 'small', data: { action: 'cancel' }, disabled: job.cancel_requested, onclick: () => act('cancel', 'Cancel') }, job.cancel_requested ? 'cancelling' : 'Cancel'));
    } else if (!job.upload_deleted_at) {
      out.push(h('button', { type: 'button', class: 'small ghost', data: { action: 'retry' }, onclick: () => act('retry', 'Retry') }, 'Retry'));
    } else {
      // No retry without the upload (the API's 409): say why the button is missing.
      out.push(h('span', { class: 'muted small', title: `upload deleted ${job.upload_deleted_at}` }, 'upload deleted: no retry'));
    }
    return out;
  }

  function row(job, report) {
    const input = job.input || {};
    return h('tr', { data: { jobId: job.id, status: job.status } },
      h('td', {}, h('span', { class: 'mono', title: job.id }, RC.shortId(job.id)), job.retry_of ? h('div', { class: 'muted small' }, 'retry of ' + RC.shortId(job.retry_of)) : null),
      h('td', {}, h('span', { class: 'badge ' + job.status }, job.status)),
      h('td', { class: 'progress-cell' }, progress(job)),
      h('td', {}, elapsed(job), h('div', { class: 'muted small' }, RC.time(job.created_at))),
      h('td', {}, RC.policyLink(job.policy_id), h('div', { class: 'muted small' }, job.env_id ? RC.user(job.env_id) : '')),
      h('td', {}, `${RC.num(input.episodes, 'int')} ep`, h('div', { class: 'muted small' }, `${RC.num(input.steps, 'int')} steps · ${input.format || ''}`)),
      h('td', {}, job.certificate_id ? RC.certLink(job.certificate_id) : h('span', { class: 'muted' }, '—')),
      h('td', { class: 'error-text' }, job.error || ''),
      h('td', { class: 'actions' }, actions(job, report)));
  }

  /** What has the keyboard focus in `body`: its job (row) and its action or link, or null. */
  function focused(body) {
    const el = document.activeElement;
    if (!el || !body.contains(el)) return null;
    const tr = el.closest('tr[data-job-id]');
    return { job: tr ? tr.dataset.jobId : null, action: el.dataset.action || null, href: el.getAttribute('href') };
  }
  /** Put the focus back on what `was` named after a redraw of `body`: the same job's same
   * button (or link); if that button is gone (a cancel finished), the job's other one. */
  function refocus(body, was) {
    if (!was) return;
    const rows = [...body.querySelectorAll('tr[data-job-id]')];
    const row = was.job ? rows.find(r => r.dataset.jobId === was.job) : body;
    if (!row) return;
    const all = [...row.querySelectorAll('button, a[href]')];
    const same = all.find(e => (was.action ? e.dataset.action === was.action : e.getAttribute('href') === was.href));
    const el = same || (was.action ? row.querySelector('button[data-action]') : null);
    if (el) el.focus();
  }

  RC.page('jobs', /^\/ui(\/jobs)?$/, async (main, _m, params) => {
    const status = params.get('status');
    if (status && !STATUSES.includes(status)) throw new Error(`unknown status filter “${status}” (one of ${STATUSES.join(', ')})`);
    const notice = h('p', { class: 'notice', role: 'status', hidden: true });
    // `refresh`: the notice says a refresh failed, and the next refresh that works clears it.
    const report = (kind, text, refresh) => {
      notice.hidden = false; notice.className = 'notice ' + kind; notice.textContent = text;
      notice.dataset.refresh = refresh ? 'failed' : '';
    };
    const filters = h('div', { class: 'filters', role: 'group', 'aria-label': 'status filter' },
      [null, ...STATUSES].map(s => h('a', { href: s ? '/ui/jobs?status=' + s : '/ui/jobs', class: 'chip' + ((s || null) === status ? ' active' : ''), data: { filter: s || 'all' } }, s || 'all')));
    const body = h('div', { id: 'jobs-body' });
    const stamp = h('small', { class: 'muted' });
    RC.setState(main, 'ready',
      h('div', { class: 'page-head' }, h('h1', {}, 'Jobs'), stamp), filters, notice, body);
    let first = true;
    await RC.every(2000, async () => {
      try {
        const page = await RC.api(RC.withCursor('/jobs?limit=100' + (status ? '&status=' + status : ''), params));
        stamp.textContent = 'updated ' + new Date().toLocaleTimeString('en-GB') + ' · refreshes every 2 s';
        if (notice.dataset.refresh === 'failed') { notice.hidden = true; notice.dataset.refresh = ''; }
        // The table is rebuilt: the keyboard focus in it moves to the new row's same control.
        const was = focused(body);
        if (!page.items.length) {
          RC.setState(body, 'empty', status ? `No ${status} jobs.` : 'No jobs yet. Submit rollouts with POST /jobs (see docs/service.md).');
        } else {
          RC.setState(body, 'ready', h('div', { class: 'card' }, RC.table(
            ['job', 'status', 'progress', 'elapsed', 'policy / env', 'input', 'certificate', 'error', ''],
            page.items.map(j => row(j, report)), { id: 'jobs', class: 'wide' }),
          h('p', { class: 'muted small' }, `${page.items.length} job${page.items.length === 1 ? '' : 's'}${params.get('cursor') ? ' (an older page)' : ', newest first'}`),
          RC.pager(page, params)));
        }
        refocus(body, was);
      } catch (e) {
        if (first) throw e;
        report('error', 'Refresh failed: ' + e.message, true);
      } finally {
        first = false;
      }
    });
  });
})();
