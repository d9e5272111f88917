// The certificate listing (/ui/certificates, tick rows to compare) and the comparison
// (/ui/compare?ids=a,b,…): statements side by side, the best of each row marked, and the
// B_t curves of every certificate overlaid.
'use strict';
(() => {
  const { h, field } = RC;

  function picker(items, chosen) {
    const selected = new Set(chosen);
    const go = h('button', { type: 'button', id: 'compare-go', disabled: selected.size < 2 }, 'Compare selected');
    const update = () => { go.disabled = selected.size < 2; go.textContent = `Compare ${selected.size} selected`; };
    go.addEventListener('click', () => { location.href = '/ui/compare?ids=' + [...selected].map(encodeURIComponent).join(','); });
    const rows = items.map(c => {
      const box = h('input', { type: 'checkbox', checked: selected.has(c.id), 'aria-label': 'select ' + c.id });
      box.addEventListener('change', () => { if (box.checked) selected.add(c.id); else selected.delete(c.id); update(); });
      return h('tr', { data: { certificateId: c.id } }, h('td', {}, box), h('td', {}, RC.certLink(c.id)), h('td', {}, RC.time(c.created_at)),
        h('td', {}, RC.policyLink(c.policy_id)), h('td', {}, c.env_id ? RC.user(c.env_id) : '—'), h('td', {}, c.method || '—'),
        h('td', {}, h('strong', {}, field('bound', c.bound, 'unit'))), h('td', {}, field('bound_raw', c.bound_raw, 'raw')));
    });
    update();
    return [h('div', { class: 'toolbar' }, go, h('small', { class: 'muted' }, ' tick two or more')),
      RC.table(['', 'certificate', 'created', 'policy', 'env', 'method', 'bound', 'bound (raw)'], rows, { id: 'certificates', class: 'wide' })];
  }

  async function listing(main, title, chosen) {
    const page = await RC.api('/certificates?limit=200');
    if (!page.items.length) {
      RC.setState(main, 'empty', 'No certificates yet: they appear here when jobs succeed.');
      return;
    }
    RC.setState(main, 'ready', h('div', { class: 'page-head' }, h('h1', {}, title)), RC.section(`${page.items.length} newest certificates`, picker(page.items, chosen)));
  }

  RC.page('certificates', /^\/ui\/certificates$/, main => listing(main, 'Certificates', []));

  const get = (o, path) => path.split('.').reduce((x, k) => (x === null || x === undefined ? undefined : x[k]), o);
  /** Rows of the comparison: [label, JSON path, format, better: 'low' | 'high' | null]. */
  const ROWS = [
    ['headline bound', 'value_risk.bound', 'unit', 'low'], ['headline bound (raw)', 'value_risk.bound_raw', 'raw', 'low'],
    ['confidence', 'value_risk.confidence', 'p', 'high'], ['test risk', 'value_risk.test', 'unit', 'low'],
    ['empirical (bound sample)', 'value_risk.empirical', 'unit', 'low'], ['headline method', 'value_risk.method', 'text', null],
    ['E[return] ≥', 'policy.return_lower_bound.value', 'ret', 'high'], ['E[return] ≤', 'policy.return_upper_bound.value', 'ret', null],
    ['P(failure) ≤', 'policy.failure_rate_upper_bound.value', 'unit', 'low'], ['CVaR ≤', 'policy.cvar_upper_bound.value', 'unit', 'low'],
    ['mean return', 'policy.mean_return', 'ret', 'high'], ['episodes', 'input.episodes', 'int', null], ['test episodes', 'input.test.episodes', 'int', null],
    ['clip C', 'config.loss.clip', 'raw', null], ['δ', 'config.delta', 'p', null], ['preset', 'config.preset', 'text', null],
    ['method', 'config.method', 'text', null], ['sample unit', 'config.sample_unit', 'text', null], ['seed', 'config.seed', 'int', null],
  ];

  /** The B_t curve to overlay: the stored rows of the headline chain, else a chain candidate. */
  function curve(c, stored) {
    if (stored.length) return stored;
    const chains = (c.value_risk.candidates || []).filter(x => Array.isArray(x.portions) && x.portions.length);
    const k = chains.find(x => x.method === 'recursive') || chains[0];
    return k ? k.portions.map(p => Object.assign({ chain: k.method }, p)) : [];
  }

  RC.page('compare', /^\/ui\/compare$/, async (main, _m, params) => {
    const ids = (params.get('ids') || '').split(',').map(s => s.trim()).filter(Boolean);
    if (ids.length < 2) return listing(main, 'Compare certificates', ids);
    const certs = await RC.mapLimit(ids, 4, id => RC.api('/certificates/' + encodeURIComponent(id)));
    const portions = await RC.mapLimit(ids, 4, id => RC.api('/certificates/' + encodeURIComponent(id) + '/portions'));
    const head = ['', ...certs.map((c, i) => h('span', {}, h('span', { class: 'swatch', data: { color: i } }), RC.certLink(c.id),
      h('div', { class: 'muted small' }, RC.user(((c.input && c.input.metadata) || {}).policy_id || ''), ' · ', RC.time(c.created_at))))];
    const rows = ROWS.map(([label, path, kind, better]) => {
      const vals = certs.map(c => get(c, path));
      const nums = vals.filter(v => typeof v === 'number');
      const differ = new Set(nums).size > 1;
      const best = better && differ ? (better === 'low' ? Math.min(...nums) : Math.max(...nums)) : null;
      return h('tr', { data: { row: path } }, h('th', { scope: 'row' }, label),
        vals.map(v => h('td', { class: best !== null && v === best ? 'best' : '' },
          kind === 'text' ? h('span', { data: { field: path } }, v === undefined || v === null ? '—' : String(v)) : field(path, v, kind))));
    });
    const chart = h('div', { id: 'chart-compare' });
    RC.setState(main, 'ready',
      h('div', { class: 'page-head' }, h('h1', {}, `Comparing ${certs.length} certificates`), h('span', { class: 'spacer' }), RC.link('/ui/compare?ids=' + ids.map(encodeURIComponent).join(',').replace(/,[^,]*$/, ''), 'drop the last')),
      RC.section('Statements side by side', h('p', { class: 'muted' }, 'The best value of each row is marked (lower bounds and risks, higher confidence and return lower bounds).'),
        h('div', { class: 'scroll' }, RC.table(head, rows, { id: 'compare', class: 'wide compare' }))),
      RC.section('B_t per portion, overlaid', chart));
    const curves = certs.map((c, i) => curve(c, portions[i].items || []));
    const indices = [...new Set(curves.flat().map(p => p.index))].sort((a, b) => a - b);
    RC.lineChart(chart, {
      x: indices, xLabel: 'portion t', yLabel: 'B_t (loss on the [0, 1] scale)', xFmt: v => String(v),
      series: certs.map((c, i) => ({ label: RC.shortId(c.id) + ' ' + ((curves[i][0] || {}).chain || c.value_risk.method), values: indices.map(t => { const p = curves[i].find(q => q.index === t); return p ? p.b_t : null; }) })),
    });
  });
})();
