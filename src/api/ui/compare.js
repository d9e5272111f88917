// The certificate listing (/ui/certificates, tick rows to compare) and the comparison
// (/ui/compare?ids=a,b,…): statements side by side, the best of each statement's row marked
// (measured numbers are not ranked), and the B_t curves of every certificate overlaid.
'use strict';
(() => {
  const { h, field } = RC;

  /** The listing's rows with a tick box each; with `remember`, the ticks are kept in the
   * page's URL (`ids=`), so that Back from the comparison finds them ticked. */
  function picker(items, chosen, remember) {
    const selected = new Set(chosen);
    const go = h('button', { type: 'button', id: 'compare-go', disabled: selected.size < 2 }, 'Compare selected');
    const update = () => {
      go.disabled = selected.size < 2;
      go.textContent = `Compare ${selected.size} selected`;
      if (!remember) return;
      const q = new URLSearchParams(location.search);
      if (selected.size) q.set('ids', [...selected].join(',')); else q.delete('ids');
      history.replaceState(null, '', location.pathname + (q.toString() ? '?' + q : ''));
      // The pager's links were made from the URL before this tick: page on with it.
      RC.syncPagers();
    };
    go.addEventListener('click', () => { location.href = '/ui/compare?ids=' + [...selected].map(encodeURIComponent).join(','); });
    const rows = items.map(c => {
      const box = h('input', { type: 'checkbox', checked: selected.has(c.id), 'aria-label': 'select ' + c.id });
      box.addEventListener('change', () => { if (box.checked) selected.add(c.id); else selected.delete(c.id); update(); });
      return h('tr', { data: { certificateId: c.id } }, h('td', {}, box), h('td', {}, RC.certLink(c.id)), h('td', {}, RC.time(c.created_at)),
        h('td', {}, RC.policyLink(c.policy_id)), h('td', {}, c.env_id ? RC.user(c.env_id) : '—'), h('td', {}, c.method || '—'),
        // Upper bounds, rounded up as on every other page (nearest could show less than holds).
        h('td', {}, h('strong', {}, field('bound', c.bound, 'unit+'))), h('td', {}, field('bound_raw', c.bound_raw, 'raw+')));
    });
    update();
    return [h('div', { class: 'toolbar' }, go, h('small', { class: 'muted' }, ' tick two or more')),
      RC.table(['', 'certificate', 'created', 'policy', 'env', 'method', 'bound', 'bound (raw)'], rows, { id: 'certificates', class: 'wide' })];
  }

  /** The ids `ids=` names, in order, as written (repeats kept: see idsOf). */
  const named = params => (params.get('ids') || '').split(',').map(s => s.trim()).filter(Boolean);
  /** The certificates `ids=` names, each once (a repeat would be compared with itself). */
  const idsOf = params => [...new Set(named(params))];
  /** A note naming the ids `ids=` repeats, or null. */
  function repeatNote(params) {
    const all = named(params);
    const twice = [...new Set(all.filter((id, i) => all.indexOf(id) !== i))];
    return twice.length ? h('p', { class: 'muted', id: 'compare-repeated' }, 'Named more than once, shown once: ',
      twice.map((id, i) => [i ? ', ' : '', RC.certLink(id)]), '.') : null;
  }

  async function listing(main, title, chosen, params, remember) {
    const page = await RC.api(RC.withCursor('/certificates?limit=200', params));
    if (!page.items.length) {
      RC.setState(main, 'empty', params.get('cursor') ? 'No older certificates.' : 'No certificates yet: they appear here when jobs succeed.');
      return;
    }
    // A chosen certificate this page does not list is named, so that the count is explained.
    const hidden = chosen.filter(id => !page.items.some(c => c.id === id));
    RC.setState(main, 'ready', h('div', { class: 'page-head' }, h('h1', {}, title)), remember ? null : repeatNote(params),
      RC.section(`${page.items.length} ${params.get('cursor') ? 'older' : 'newest'} certificates`,
        hidden.length ? h('p', { class: 'muted', id: 'also-selected' }, 'also selected: ', hidden.map((id, i) => [i ? ', ' : '', RC.certLink(id)])) : null,
        picker(page.items, chosen, remember), RC.pager(page, params)));
  }

  RC.page('certificates', /^\/ui\/certificates$/, (main, _m, params) => listing(main, 'Certificates', idsOf(params), params, true));

  const get = (o, path) => path.split('.').reduce((x, k) => (x === null || x === undefined ? undefined : x[k]), o);
  /**
   * Rows of the comparison: [label, JSON path, format, better: 'low' | 'high' | null, kind].
   * A bound's format rounds away from what it states (`+` up, `-` down). Only statements
   * (bounds, confidences) are ranked: a measured number (test risk, empirical risk, mean
   * return) states nothing, and a higher mean return certifies no better policy. `kind`
   * says when values of a row are comparable at all: 'value' rows bound each critic's error on its own
   * rollouts, comparable only at one clip and one sample unit (and no sign of which policy
   * is better); 'comparison' rows only among certificates with one incumbent; a bound's
   * row only among certificates that state it with one confidence.
   */
  const ROWS = [
    ['headline bound', 'value_risk.bound', 'unit+', 'low', 'value'], ['headline bound (raw)', 'value_risk.bound_raw', 'raw+', 'low', 'value'],
    ['confidence', 'value_risk.confidence', 'p-', 'high', 'value'], ['test risk', 'value_risk.test', 'unit', null, 'value'],
    ['empirical (bound sample)', 'value_risk.empirical', 'unit', null, 'value'], ['headline method', 'value_risk.method', 'text', null],
    ['E[return] ≥', 'policy.return_lower_bound.value', 'ret-', 'high'], ['E[return] ≤', 'policy.return_upper_bound.value', 'ret+', null],
    ['P(failure) ≤', 'policy.failure_rate_upper_bound.value', 'unit+', 'low'], ['CVaR ≤', 'policy.cvar_upper_bound.value', 'unit+', 'low'],
    ['mean return', 'policy.mean_return', 'ret', null],
    ['incumbent', 'incumbent_id', 'text', null],
    ['E[return] − incumbent’s ≥', 'comparison.return_difference_lower_bound.value', 'ret-', 'high', 'comparison'],
    ['E[return] − incumbent’s ≤', 'comparison.return_difference_upper_bound.value', 'ret+', null, 'comparison'],
    ['P(failure) − incumbent’s ≤', 'comparison.failure_rate_difference_upper_bound.value', 'unit+', 'low', 'comparison'],
    ['episodes', 'input.episodes', 'int', null], ['test episodes', 'input.test.episodes', 'int', null],
    ['clip C', 'config.loss.clip', 'raw', null], ['δ', 'config.delta', 'p+', null], ['preset', 'config.preset', 'text', null],
    ['method', 'config.method', 'text', null], ['sample unit', 'config.sample_unit', 'text', null], ['seed', 'config.seed', 'int', null],
  ];
  const same = (certs, path) => new Set(certs.map(c => RC.json(get(c, path) ?? null))).size === 1;
  /** The path of the confidence the statement of row `path` holds with, or null. */
  const confidenceOf = path => (path.endsWith('.value') ? path.replace(/\.value$/, '.confidence')
    : path.startsWith('value_risk.') ? 'value_risk.confidence' : null);
  /**
   * Why the values of row `path` of `kind` are not ranked among `certs`, or null when they
   * are. Bounds held with other confidences are not ranked either: at a lower confidence
   * (a larger δ) the same data give a tighter bound, which would be marked best for it.
   */
  function unranked(certs, kind, path) {
    if (kind === 'value' && !same(certs, 'config.loss.clip')) return 'the clips differ';
    if (kind === 'value' && !same(certs, 'config.sample_unit')) return 'the sample units differ';
    if (kind === 'comparison' && !same(certs.filter(c => c.comparison), 'incumbent_id')) return 'the incumbents differ';
    const conf = confidenceOf(path);
    if (conf && conf !== path && !same(certs.filter(c => get(c, conf) !== undefined), conf)) {
      return 'the confidences differ (at a lower one the same data give a tighter bound)';
    }
    return null;
  }

  /** A cell of row `path`: a number field, or text (the incumbent as a link). */
  function cell(path, kind, v) {
    if (kind !== 'text') return field(path, v, kind);
    if (v === undefined || v === null) return h('span', { data: { field: path } }, '—');
    return path === 'incumbent_id' ? RC.certLink(String(v)) : h('span', { data: { field: path } }, String(v));
  }

  /** The B_t curve to overlay: one chain (the headline's, else recursive, else the first) of
   *  the stored rows, which hold every fitted chain, else of the certificate's candidates. */
  function curve(c, stored) {
    const rows = stored.length ? stored : (c.value_risk.candidates || [])
      .filter(x => Array.isArray(x.portions) && x.portions.length)
      .flatMap(k => k.portions.map(p => Object.assign({ chain: k.method }, p)));
    const names = [...new Set(rows.map(p => p.chain))];
    const pick = [c.value_risk.method, 'recursive'].find(n => names.includes(n)) || names[0];
    return rows.filter(p => p.chain === pick);
  }

  RC.page('compare', /^\/ui\/compare$/, async (main, _m, params) => {
    const ids = idsOf(params);
    if (ids.length < 2) return listing(main, 'Compare certificates', ids, params, false);
    const certs = await RC.mapLimit(ids, 4, id => RC.api('/certificates/' + encodeURIComponent(id)));
    const portions = await RC.mapLimit(ids, 4, id => RC.api('/certificates/' + encodeURIComponent(id) + '/portions'));
    // The swatch takes its series' colour (through the CSSOM: the CSP allows no inline style).
    const swatch = i => { const el = h('span', { class: 'swatch' }); el.style.backgroundColor = RC.colors[i % RC.colors.length]; return el; };
    const head = ['', ...certs.map((c, i) => h('span', {}, swatch(i), RC.certLink(c.id),
      h('div', { class: 'muted small' }, RC.user(((c.input && c.input.metadata) || {}).policy_id || ''), ' · ', RC.time(c.created_at))))];
    const notes = new Set();
    const rows = ROWS.filter(([, path, , , kind]) => kind !== 'comparison' || certs.some(c => get(c, path) !== undefined))
      .map(([label, path, kind, better, rowKind]) => {
        const vals = certs.map(c => get(c, path));
        const nums = vals.filter(v => typeof v === 'number');
        const why = better ? unranked(certs, rowKind, path) : null;
        if (why && new Set(nums).size > 1) notes.add(`${label}: not ranked, ${why}`);
        const best = better && !why && new Set(nums).size > 1 ? (better === 'low' ? Math.min(...nums) : Math.max(...nums)) : null;
        return h('tr', { data: { row: path } }, h('th', { scope: 'row' }, label),
          vals.map(v => h('td', { class: best !== null && v === best ? 'best' : '' }, cell(path, kind, v))));
      });
    const chart = h('div', { id: 'chart-compare' });
    RC.setState(main, 'ready',
      h('div', { class: 'page-head' }, h('h1', {}, `Comparing ${certs.length} certificates`), h('span', { class: 'spacer' }), RC.link('/ui/compare?ids=' + ids.map(encodeURIComponent).join(',').replace(/,[^,]*$/, ''), 'drop the last')),
      RC.section('Statements side by side',
        repeatNote(params),
        h('p', { class: 'muted' }, 'The best value of each statement’s row is marked (lower upper bounds, higher confidence and lower bounds); measured numbers (test risk, empirical risk, mean return) are not ranked. ',
          'The value-risk rows bound each critic’s error on its own policy’s rollouts: they say how far each certificate’s value estimates can be trusted, not which policy is better. ',
          'Which policy is better is certified only by a candidate compared with its incumbent (the incumbent rows).'),
        notes.size ? h('ul', { class: 'notes', id: 'compare-notes' }, [...notes].map(n => h('li', {}, n))) : null,
        h('div', { class: 'scroll' }, RC.table(head, rows, { id: 'compare', class: 'wide compare' }))),
      RC.section('B_t per portion, overlaid', chart));
    const curves = certs.map((c, i) => curve(c, portions[i].items || []));
    const indices = [...new Set(curves.flat().map(p => p.index))].sort((a, b) => a - b);
    RC.lineChart(chart, {
      x: indices, xLabel: 'portion t', yLabel: 'B_t (loss on the [0, 1] scale)', xFmt: v => String(v),
      series: certs.map((c, i) => ({ label: RC.shortId(c.id) + ' ' + ((curves[i][0] || {}).chain || c.value_risk.method), kind: 'unit+', values: indices.map(t => { const p = curves[i].find(q => q.index === t); return p ? p.b_t : null; }) })),
    });
  });
})();
