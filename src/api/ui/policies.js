// The policies (/ui/policies, from GET /policies) and one policy's history
// (/ui/policies/{policy_id}): every certificate of the policy, oldest first, with its
// headline bound, test risk, return lower bound and failure bound over time, and the verdict
// of a gate (metric + target or a named policy) on each.
'use strict';
(() => {
  const { h, field } = RC;
  const HISTORY_MAX = 200;

  RC.page('policies', /^\/ui\/policies$/, async main => {
    const page = await RC.api('/policies');
    if (!page.items.length) {
      // policy_id comes from the upload's metadata only (POST /jobs refuses a ?policy_id=).
      RC.setState(main, 'empty', 'No certificates with a policy_id yet: a certificate has one when the metadata of its rollouts names it '
        + '(the "metadata" object of a JSON or JSONL upload, or the MCAP Metadata record named rollout; see docs/formats.md).');
      return;
    }
    RC.setState(main, 'ready', h('div', { class: 'page-head' }, h('h1', {}, 'Policies')),
      RC.section(`${page.items.length} policies`, RC.table(['policy', 'environments', 'certificates', 'latest', 'latest bound', 'latest bound (raw)'],
        page.items.map(p => h('tr', { data: { policyId: p.policy_id } },
          h('td', {}, RC.policyLink(p.policy_id)),
          h('td', {}, (p.env_ids || []).length ? p.env_ids.map((e, i) => [i ? ', ' : '', RC.user(e)]) : '—'),
          h('td', {}, RC.num(p.certificates, 'int')),
          h('td', {}, RC.certLink(p.latest.id), h('div', { class: 'muted small' }, RC.time(p.latest.created_at))),
          h('td', {}, field('latest.bound', p.latest.bound, 'unit+')),
          h('td', {}, field('latest.bound_raw', p.latest.bound_raw, 'raw+')))), { id: 'policies', class: 'wide' }),
      page.truncated ? h('p', { class: 'muted' }, 'Only the 10,000 policies with the newest certificates are listed.') : null));
  });

  /** The numbers of a certificate the history shows (null where it has none). */
  function summary(c) {
    const v = c.value_risk || {};
    const p = c.policy || {};
    const val = k => (p[k] && typeof p[k].value === 'number' ? p[k].value : null);
    return {
      id: c.id, created_at: c.created_at, t: Date.parse(c.created_at) / 1000, method: v.method,
      bound: v.bound, bound_raw: v.bound_raw, test: typeof v.test === 'number' ? v.test : null,
      return_lb: val('return_lower_bound'), failure_ub: val('failure_rate_upper_bound'),
      episodes: c.input ? c.input.episodes : null,
    };
  }

  RC.page('policy', /^\/ui\/policies\/([^/]+)$/, async (main, m) => {
    const policy = m[1];
    document.title = 'riskcert · policy ' + RC.userText(policy);
    const list = await RC.all('/certificates?policy_id=' + encodeURIComponent(policy), HISTORY_MAX);
    if (!list.length) {
      RC.setState(main, 'empty', 'No certificates for policy “', RC.user(policy), '”. ', RC.link('/ui/policies', 'All policies'));
      return;
    }
    const chronological = list.slice(0, HISTORY_MAX).reverse();
    const certs = await RC.mapLimit(chronological, 4, s => RC.api('/certificates/' + encodeURIComponent(s.id)));
    const rows = certs.map(summary);
    const verdictCells = new Map();
    const chart = h('div', { id: 'chart-history' });
    const gateOut = h('p', { id: 'gate-summary', class: 'muted', role: 'status' });
    const table = RC.table(['#', 'created', 'certificate', 'method', 'episodes', 'bound', 'bound (raw)', 'test risk', 'E[return] ≥', 'P(failure) ≤', 'gate'],
      rows.map((r, i) => {
        const cell = h('td', { class: 'verdict-cell' }, h('span', { class: 'muted' }, '—'));
        verdictCells.set(r.id, cell);
        return h('tr', { data: { certificateId: r.id, index: i } },
          h('td', {}, i + 1), h('td', {}, RC.time(r.created_at)), h('td', {}, RC.certLink(r.id)), h('td', {}, r.method || '—'),
          h('td', {}, RC.num(r.episodes, 'int')),
          h('td', {}, h('strong', {}, field('value_risk.bound', r.bound, 'unit+'))), h('td', {}, field('value_risk.bound_raw', r.bound_raw, 'raw+')),
          h('td', {}, field('value_risk.test', r.test, 'unit')), h('td', {}, field('policy.return_lower_bound.value', r.return_lb, 'ret-')),
          h('td', {}, field('policy.failure_rate_upper_bound.value', r.failure_ub, 'unit+')), cell);
      }), { id: 'history', class: 'wide' });
    const form = RC.gateForm(async q => {
      gateOut.textContent = 'Asking the gate for every certificate…';
      const verdicts = new Map();
      const counts = { pass: 0, fail: 0, inconclusive: 0 };
      try {
        await RC.mapLimit(rows, 4, async r => {
          const v = await RC.api(`/certificates/${encodeURIComponent(r.id)}/gate?${q}`, { accept: [412] });
          counts[v.verdict] = (counts[v.verdict] || 0) + 1;
          verdicts.set(r.id, v.verdict);
          const cell = RC.clear(verdictCells.get(r.id));
          cell.dataset.verdict = v.verdict;
          cell.append(h('span', { class: 'badge ' + v.verdict, title: v.reason }, v.verdict));
        });
        gateOut.textContent = `${q}: ${counts.pass} pass, ${counts.fail} fail, ${counts.inconclusive} inconclusive.`;
        draw(verdicts);
      } catch (e) {
        gateOut.textContent = 'The gate refused: ' + e.message;
      }
    });
    const first = rows[0], last = rows[rows.length - 1];
    // Every bound of the history, not only the first and the last; and no claim that one
    // certificate is better than another: two separate bounds certify no difference (a
    // candidate certified with incumbent= does).
    const bounds = rows.map(r => r.bound).filter(b => typeof b === 'number');
    const ub = x => RC.num(x, 'unit+');
    const trend = rows.length < 2 ? 'one certificate so far'
      : bounds.length < 2 ? 'too few headline bounds to follow'
        : `headline bound ${ub(first.bound)} (oldest) to ${ub(last.bound)} (latest), between ${ub(Math.min(...bounds))} and ${ub(Math.max(...bounds))} over the history; `
          + 'each holds on its own: a difference between them is not certified (certify a candidate with incumbent= for that)';
    RC.setState(main, 'ready',
      h('div', { class: 'page-head' }, h('h1', {}, 'Policy ', h('bdi', { id: 'policy-id' }, policy)), h('span', { class: 'spacer' }),
        RC.link('/ui/compare?ids=' + rows.slice(-4).map(r => encodeURIComponent(r.id)).join(','), 'compare the latest')),
      h('p', { class: 'lead', id: 'trend' }, `${rows.length} certificate${rows.length === 1 ? '' : 's'}, oldest first; ${trend}.`,
        list.length > HISTORY_MAX ? ` (the newest ${HISTORY_MAX} shown)` : ''),
      RC.section('Over time', h('p', { class: 'muted' }, 'Lower is better for the bounds and the test risk (left axis); higher is better for the return lower bound (right axis).'), chart),
      RC.section('Gate every certificate', form, gateOut),
      RC.section('Certificates', table));
    /** The history plot; with `verdicts`, each certificate's headline marked by its verdict. */
    const VERDICT_COLORS = { pass: '#15803d', fail: '#b91c1c', inconclusive: '#b45309' };
    const draw = verdicts => RC.lineChart(chart, {
      x: rows.map(r => r.t), time: true, xLabel: 'certificate created (UTC)', yLabel: '[0, 1] scale',
      series: [
        // `kind`: the legend's format, a bound's rounded away from what it states (as the table's).
        { label: 'headline bound', kind: 'unit+', values: rows.map(r => r.bound) },
        { label: 'test risk', values: rows.map(r => r.test), color: RC.colors[2] },
        { label: 'P(failure) ≤', kind: 'unit+', values: rows.map(r => r.failure_ub), color: RC.colors[3] },
        { label: 'E[return] ≥', kind: 'ret-', values: rows.map(r => r.return_lb), color: RC.colors[4], scale: 'ret', dash: [6, 4] },
        ...(verdicts ? ['pass', 'fail', 'inconclusive'].map(k => ({
          label: 'gate ' + k, kind: 'unit+', color: VERDICT_COLORS[k], markers: true,
          values: rows.map(r => (verdicts.get(r.id) === k ? r.bound : null)),
        })) : []),
      ],
      y2: { label: 'return', scale: 'ret' },
    });
    draw(null);
  }, 'A policy’s address is /ui/policies/{policy_id}, the id percent-encoded (team/ppo@v2 is /ui/policies/team%2Fppo%40v2), as the policies page links it.');
})();
