// The certificate page (/ui/certificates/{id}): the headline in words, B_t and E_t per
// portion, every candidate and baseline beside the headline and the test risk, the policy
// statements, the input, the resolved config, a gate tester and the JSON download.
// Every number shown is an RC.field (data-field = its JSON path), so tests can check it.
'use strict';
(() => {
  const { h, field } = RC;

  /** The gateable statements (src/certify/gate.rs STATEMENTS): metric → comparison. */
  RC.GATE_METRICS = [
    ['value_risk.bound', 'max'], ['value_risk.bound_raw', 'max'],
    ['policy.failure_rate_upper_bound', 'max'], ['policy.cvar_upper_bound', 'max'],
    ['policy.return_upper_bound', 'max'], ['policy.return_lower_bound', 'min'],
    ['comparison.failure_rate_difference_upper_bound', 'max'], ['comparison.return_difference_lower_bound', 'min'],
  ];
  const UNIT_WORDS = { episode: 'per episode (mean over its steps)', transition: 'per transition' };
  const ASSUME_WORDS = {
    iid_episodes: 'episodes are i.i.d. draws of the policy in its environment (independent seeds)',
    iid_transitions: 'transitions are i.i.d. (sample_unit=transition: a stronger assumption than i.i.d. episodes)',
    independent_repeats: 'episodes that repeat another step for step are independent draws that coincided, not copies (repeated_episodes=independent)',
    given_order: 'the file’s episode order is the collection order, chosen without looking at outcomes (episode_order=given)',
    chosen_order_key: 'the order key given in the settings was chosen without looking at outcomes (order_key)',
  };

  /** The headline sentence, with fields. */
  function headline(c) {
    const v = c.value_risk;
    const clip = c.config && c.config.loss ? c.config.loss.clip : null;
    const unit = (c.config && c.config.sample_unit) || 'episode';
    return h('div', { class: 'headline', id: 'headline' },
      h('p', { class: 'statement' },
        'With probability ≥ ', field('value_risk.confidence', v.confidence, 'p-'),
        ' the critic’s expected clipped squared error of the return-to-go, ', UNIT_WORDS[unit] || unit,
        ', is at most ', h('strong', {}, field('value_risk.bound', v.bound, 'unit+')),
        ' on the [0, 1] scale, i.e. ', h('strong', {}, field('value_risk.bound_raw', v.bound_raw, 'raw+')),
        ' raw (squared return units; clip C = ', field('config.loss.clip', clip, 'raw'), ').'),
      h('div', { class: 'tiles' },
        tile('bound', field('value_risk.bound', v.bound, 'unit+'), '[0, 1] scale'),
        tile('bound, raw', field('value_risk.bound_raw', v.bound_raw, 'raw+'), 'return²'),
        tile('confidence', field('value_risk.confidence', v.confidence, 'p-'), `δ = ${v.delta}, δ_mc = ${v.delta_mc}`),
        tile('test risk', field('value_risk.test', v.test, 'unit'), v.test_raw !== undefined && v.test_raw !== null ? [field('value_risk.test_raw', v.test_raw, 'raw'), ' raw'] : 'no test rollouts'),
        tile('empirical', field('value_risk.empirical', v.empirical, 'unit'), 'on the bound sample'),
        tile('method', h('span', { data: { field: 'value_risk.method' } }, v.method), c.config && c.config.method === 'select' ? 'chosen by method=select' : 'config.method')),
      h('p', { class: 'assumes' }, 'Assumes: ',
        (c.assumes || []).map((a, i) => [i ? '; ' : '', h('span', { class: 'badge neutral', title: a, data: { assumption: a } }, a), ' ', ASSUME_WORDS[a] || ''])),
      v.union ? h('p', { class: 'muted small' }, v.union) : null);
  }
  const tile = (label, value, note) => h('div', { class: 'tile' }, h('div', { class: 'tile-label' }, label), h('div', { class: 'tile-value' }, value), h('div', { class: 'tile-note' }, note));

  /** Every statement about the value predictor: candidates, then baselines. */
  function valueStatements(c) {
    const v = c.value_risk;
    const out = (v.candidates || []).map((k, i) => ({
      label: k.method + (k.chosen ? ' ★' : ''), kind: k.kind, path: `value_risk.candidates.${i}`, s: k,
      test: k.chosen ? v.test : undefined, testPath: k.chosen ? 'value_risk.test' : `value_risk.candidates.${i}.test`, headline: !!k.chosen,
    }));
    if (!out.length) out.push({ label: v.method + ' ★', kind: 'headline', path: 'value_risk', s: v, test: v.test, testPath: 'value_risk.test', headline: true });
    for (const [name, b] of Object.entries(c.baselines || {})) {
      if (b && typeof b === 'object' && typeof b.bound === 'number') out.push({ label: 'baseline ' + name, kind: 'baseline', path: `baselines.${name}`, s: b, test: b.test, testPath: `baselines.${name}.test` });
    }
    return out;
  }

  function statementsSection(c) {
    const rows = valueStatements(c);
    const chart = h('div', { id: 'chart-candidates' });
    const table = RC.table(['statement', 'kind', 'confidence', 'n', 'empirical', 'bound', 'bound (raw)', 'test risk'],
      rows.map(r => h('tr', { class: r.headline ? 'chosen' : '', data: { statement: r.path } },
        h('td', {}, r.label, r.s.description ? h('div', { class: 'muted small' }, r.s.description) : null),
        h('td', {}, r.kind || ''),
        h('td', {}, field(r.path + '.confidence', r.s.confidence, 'p-')),
        h('td', {}, field(r.path + '.n', r.s.n, 'int')),
        h('td', {}, field(r.path + '.empirical', r.s.empirical, 'unit')),
        h('td', {}, h('strong', {}, field(r.path + '.bound', r.s.bound, 'unit+'))),
        h('td', {}, field(r.path + '.bound_raw', r.s.bound_raw, 'raw+')),
        h('td', {}, field(r.testPath, r.test, 'unit')))), { id: 'statements' });
    const sec = RC.section('Headline beside every candidate and baseline',
      h('p', { class: 'muted' }, '★ marks the headline. Bounds hold with the probability in their row; the test risk is measured on the test rollouts (not a bound).'),
      chart, table);
    return { sec, draw: () => RC.barChart(chart, {
      labels: rows.map(r => r.label),
      groups: [
        { label: 'bound', kind: 'unit+', values: rows.map(r => r.s.bound) },
        { label: 'test risk', values: rows.map(r => (typeof r.test === 'number' ? r.test : null)), color: RC.colors[2] },
        { label: 'empirical', values: rows.map(r => (typeof r.s.empirical === 'number' ? r.s.empirical : null)), color: RC.colors[3] },
      ],
      yLabel: 'clipped squared error, [0, 1]',
    }) };
  }

  /** Chains → portions: each candidate chain and the headline's, then the stored rows (every
   *  fitted chain) in their place. */
  function chains(c, stored) {
    const by = new Map();
    for (const k of c.value_risk.candidates || []) if (Array.isArray(k.portions) && k.portions.length) by.set(k.method, k.portions);
    if ((c.value_risk.portions || []).length) by.set(c.value_risk.method, c.value_risk.portions);
    const rows = new Map();
    for (const p of stored) { if (!rows.has(p.chain)) rows.set(p.chain, []); rows.get(p.chain).push(p); }
    for (const [k, v] of rows) by.set(k, v);
    return by;
  }

  function portionsSection(c, stored) {
    const by = chains(c, stored);
    const C = c.config && c.config.loss ? c.config.loss.clip : 1;
    const chart = h('div', { id: 'chart-portions' });
    const tables = [];
    for (const [chain, ps] of by) {
      tables.push(h('h3', {}, chain), RC.table(['portion', 'episodes', 'n train', 'n bound', 'KL', 'ε', 'E_t', 'B_t', 'B_t raw'],
        ps.map(p => h('tr', { data: { chain, portion: p.index } },
          h('td', {}, p.index), h('td', {}, p.episodes ? `${p.episodes[0]}..${p.episodes[1]}` : '—'),
          h('td', {}, RC.num(p.n_train, 'int')), h('td', {}, RC.num(p.n_bound, 'int')),
          h('td', {}, RC.num(p.kl, 'raw')), h('td', {}, RC.num(p.epsilon, 'unit')),
          h('td', {}, RC.num(p.e_t, 'unit+')), h('td', {}, h('strong', { data: { bt: p.b_t } }, RC.num(p.b_t, 'unit+'))),
          h('td', {}, RC.num(typeof p.b_t === 'number' ? p.b_t * C : null, 'raw+')))), { class: 'portions', data: { chain } }));
    }
    const sec = RC.section('B_t and E_t per portion',
      by.size ? h('p', { class: 'muted' }, 'B_t bounds the risk of the portion’s posterior; E_t the excess over the previous one (recursive chains). Left axis [0, 1]; right axis raw (× C).')
        : h('p', { class: 'empty' }, 'This certificate’s headline has no portion chain (e.g. a holdout or constant headline without chain candidates).'),
      chart, tables.length ? h('details', {}, h('summary', {}, 'every portion'), tables) : null);
    const indices = [...new Set([...by.values()].flat().map(p => p.index))].sort((a, b) => a - b);
    const series = [];
    [...by].forEach(([chain, ps], ci) => {
      const at = i => ps.find(p => p.index === i);
      const color = RC.colors[ci % RC.colors.length];
      // B_t and E_t are upper bounds: their hover values round up, as in the table.
      series.push({ label: `${chain} B_t`, kind: 'unit+', color, values: indices.map(i => (at(i) ? at(i).b_t : null)) });
      if (ps.some(p => typeof p.e_t === 'number')) series.push({ label: `${chain} E_t`, kind: 'unit+', color, dash: [6, 4], values: indices.map(i => (at(i) && typeof at(i).e_t === 'number' ? at(i).e_t : null)) });
    });
    return { sec, draw: () => by.size && RC.lineChart(chart, {
      x: indices, series, xLabel: 'portion t', yLabel: 'bound (loss on the [0, 1] scale)',
      y2: { label: 'raw (× C)', values: v => RC.num(v * C, 'raw') }, xFmt: v => String(v),
    }) };
  }

  function policySection(c) {
    const p = c.policy;
    if (!p) return RC.section('Policy statements', h('p', { class: 'empty' }, 'No policy statements.'));
    // The bound's format rounds away from what it states (`-`: down, `+`: up).
    const names = [['return_lower_bound', 'E[return] ≥', 'ret-'], ['return_upper_bound', 'E[return] ≤', 'ret+'],
      ['failure_rate_upper_bound', 'P(failure) ≤', 'unit+'], ['cvar_upper_bound', 'CVaR of normalized loss ≤', 'unit+']];
    const rows = names.filter(([k]) => p[k]).map(([k, label, kind]) => statementRow('policy.' + k, p[k], label, kind));
    return RC.section('Policy statements',
      RC.dl([['episodes', field('policy.episodes', p.episodes, 'int')], ['mean return', field('policy.mean_return', p.mean_return, 'ret')],
        ['failures', [field('policy.failures', p.failures, 'int'), ' — ', p.failure_definition || '']]]),
      rows.length ? RC.table(['statement', 'bound', 'empirical', 'confidence', 'n', 'method', 'meaning'], rows, { id: 'policy-statements' })
        : h('p', { class: 'empty' }, 'No policy statements (no return range declared).'),
      (p.notes || []).map(n => h('p', { class: 'muted small' }, n)));
  }

  /** One row of a statement table: name, bound in `kind`, empirical, confidence, n, method, meaning. */
  function statementRow(path, st, label, kind) {
    return h('tr', { data: { statement: path } },
      h('td', {}, path.split('.').pop().replace(/_/g, ' ')),
      h('td', {}, label, ' ', h('strong', {}, field(`${path}.value`, st.value, kind))),
      h('td', {}, field(`${path}.empirical`, st.empirical, kind.slice(0, -1))),
      h('td', {}, field(`${path}.confidence`, st.confidence, 'p-')),
      h('td', {}, field(`${path}.n`, st.n, 'int')),
      h('td', {}, st.method || ''),
      h('td', { class: 'small' }, st.meaning || ''));
  }

  /**
   * The candidate against its incumbent: the incumbent (a link to its certificate, when its
   * id was recorded), and the comparison statements as the policy statements are shown.
   */
  function comparisonSection(c) {
    const k = c.comparison;
    const inc = k.incumbent || {};
    const names = [['return_difference_lower_bound', 'E[return] − incumbent’s ≥', 'ret-'],
      ['return_difference_upper_bound', 'E[return] − incumbent’s ≤', 'ret+'],
      ['failure_rate_difference_upper_bound', 'P(failure) − incumbent’s ≤', 'unit+']];
    const rows = names.filter(([n]) => k[n]).map(([n, label, kind]) => statementRow('comparison.' + n, k[n], label, kind));
    return RC.section('Comparison with the incumbent',
      RC.dl([
        ['incumbent', c.incumbent_id ? h('span', { id: 'incumbent' }, RC.certLink(c.incumbent_id), ' ', RC.link('/ui/compare?ids=' + [c.incumbent_id, c.id].map(encodeURIComponent).join(','), 'compare side by side'))
          : h('span', { class: 'muted', id: 'incumbent' }, 'no certificate id recorded (riskcert certify --incumbent without --incumbent-id)')],
        ['incumbent rollouts', [field('comparison.incumbent.episodes', inc.episodes, 'int'), ' episodes, mean return ', field('comparison.incumbent.mean_return', inc.mean_return, 'ret'),
          ', ', field('comparison.incumbent.failures', inc.failures, 'int'), ' failures; sha256 ', h('code', { class: 'digest' }, inc.sha256 || '—')]],
        ['mean return difference', field('comparison.mean_return_difference', k.mean_return_difference, 'ret')],
      ]),
      RC.table(['statement', 'bound', 'empirical', 'confidence', 'n', 'method', 'meaning'], rows, { id: 'comparison-statements' }),
      names.some(([n]) => !k[n]) ? h('p', { class: 'muted small' }, 'A statement that is absent needs a declared return range (return_range=MIN,MAX).') : null,
      (k.notes || []).map(n => h('p', { class: 'muted small' }, n)));
  }

  function inputSection(c) {
    const i = c.input || {};
    const meta = i.metadata || {};
    return RC.section('Input',
      RC.dl([
        ['episodes', field('input.episodes', i.episodes, 'int')], ['steps', field('input.steps', i.steps, 'int')],
        ['observation / action dims', `${i.obs_dim ?? '—'} / ${i.act_dim ?? '—'}`],
        ['format', `${i.format || '—'}${i.compression === 'none' ? ', uncompressed' : i.compression ? ' (' + i.compression + ')' : ''}, ${RC.num(i.bytes, 'int')} bytes`],
        ['sha256 (upload)', h('code', { class: 'digest' }, i.sha256 || '—')],
        ['sha256 (content)', h('code', { class: 'digest' }, i.content_sha256 || '—')],
        i.test ? ['test rollouts', [field('input.test.episodes', i.test.episodes, 'int'), ' episodes, ', RC.num(i.test.steps, 'int'), ' steps, ', h('code', { class: 'digest' }, i.test.sha256 || '')]] : ['test rollouts', 'none'],
      ]),
      h('h3', {}, 'metadata'),
      Object.keys(meta).length ? RC.table(['key', 'value'], Object.entries(meta).map(([k, v]) => h('tr', {}, h('td', {}, k), h('td', {}, typeof v === 'string' ? v : RC.json(v)))), { class: 'kv-table' })
        : h('p', { class: 'empty' }, 'no metadata'));
  }

  function flatten(obj, prefix, out) {
    for (const [k, v] of Object.entries(obj || {})) {
      const key = prefix ? prefix + '.' + k : k;
      if (v && typeof v === 'object' && !Array.isArray(v)) flatten(v, key, out);
      else out.push([key, RC.json(v)]); // a seed past 2^53 as its digits (RC.parse kept it)
    }
    return out;
  }

  function configSection(c) {
    const rows = flatten(c.config, '', []);
    return RC.section('Resolved configuration',
      h('p', { class: 'muted' }, `${rows.length} settings, every default resolved (what the certificate was made with).`),
      h('details', {}, h('summary', {}, 'show all settings'),
        RC.table(['key', 'value'], rows.map(([k, v]) => h('tr', {}, h('td', { class: 'mono' }, k), h('td', { class: 'mono' }, v))), { id: 'config', class: 'kv-table' })));
  }

  /**
   * The gate form: a metric and target (with the confidence, the assumptions allowed and, for
   * a comparison, the incumbents trusted), or a named policy (with the incumbent, for one
   * that takes it from the request) → the API's verdict. A comparison gate passes only
   * against an incumbent it names (docs/gates.md), so its field shows with the comparison
   * metrics and a named policy, and a comparison metric asks for it before the API is.
   */
  RC.gateForm = function gateForm(onGate) {
    const metric = h('select', { id: 'gate-metric' }, RC.GATE_METRICS.map(([m]) => h('option', { value: m }, m)));
    const cmp = h('select', { id: 'gate-cmp' }, h('option', { value: 'max' }, '≤ max'), h('option', { value: 'min' }, '≥ min'));
    const target = h('input', { id: 'gate-target', type: 'number', step: 'any', placeholder: 'target', required: true });
    const conf = h('input', { id: 'gate-confidence', type: 'number', step: 'any', min: 0, max: 1, placeholder: '0.95' });
    const allow = h('input', { id: 'gate-allow', type: 'text', placeholder: 'e.g. iid_transitions' });
    const incumbent = h('input', { id: 'gate-incumbent', type: 'text', placeholder: 'trusted incumbent certificate id' });
    const incumbentLabel = h('label', { hidden: true }, 'incumbent ', incumbent);
    const comparing = () => metric.value.startsWith('comparison.');
    const policy = h('input', { id: 'gate-policy', type: 'text', placeholder: 'named policy (optional)' });
    // A named policy may take its incumbent from the request (docs/gates.md): the field
    // shows for one too.
    const showIncumbent = () => { incumbentLabel.hidden = !comparing() && policy.value.trim() === ''; };
    metric.addEventListener('change', () => {
      cmp.value = RC.GATE_METRICS.find(x => x[0] === metric.value)[1];
      showIncumbent();
    });
    policy.addEventListener('input', showIncumbent);
    const form = h('form', { class: 'gate-form', id: 'gate-form' },
      h('label', {}, 'metric ', metric), h('label', {}, cmp), h('label', {}, 'target ', target),
      h('label', {}, 'min confidence ', conf), h('label', {}, 'allow ', allow), incumbentLabel,
      h('span', { class: 'or' }, 'or'), h('label', {}, 'gate policy ', policy),
      h('button', { type: 'submit' }, 'Test gate'));
    // Nothing to ask the API: say so at the field (the request would only come back a 400).
    const refuse = (input, why) => {
      input.setCustomValidity(why);
      input.reportValidity();
    };
    form.addEventListener('submit', ev => {
      ev.preventDefault();
      const q = new URLSearchParams();
      if (policy.value.trim()) {
        q.set('policy', policy.value.trim());
        if (incumbent.value.trim()) q.set('incumbent', incumbent.value.trim());
      } else if (target.value.trim() === '') return refuse(target, 'give a target, or a gate policy');
      else if (comparing() && incumbent.value.trim() === '') {
        return refuse(incumbent, 'name the incumbent certificate this gate trusts');
      } else {
        q.set('metric', metric.value);
        q.set(cmp.value, target.value);
        if (conf.value) q.set('min_confidence', conf.value);
        if (allow.value.trim()) q.set('allow', allow.value.trim());
        if (comparing()) q.set('incumbent', incumbent.value.trim());
      }
      onGate(q);
    });
    target.required = false;
    for (const input of [target, incumbent]) input.addEventListener('input', () => input.setCustomValidity(''));
    return form;
  };

  /** A verdict (the API's Verdict JSON) as a badge, its reason and its requirements. */
  RC.verdict = function verdict(v) {
    return h('div', { class: 'verdict', data: { verdict: v.verdict } },
      h('span', { class: 'badge ' + v.verdict }, v.verdict.toUpperCase()), ' ', v.reason || '',
      (v.requirements || []).length ? h('ul', { class: 'small' }, v.requirements.map(r => h('li', {}, r.met ? '✓ ' : '✗ ', r.detail))) : null);
  };

  function gateSection(c) {
    const out = h('div', { id: 'gate-result', role: 'status' });
    const form = RC.gateForm(async q => {
      RC.setState(out, 'loading', 'Asking the gate…');
      try {
        const v = await RC.api(`/certificates/${encodeURIComponent(c.id)}/gate?${q}`, { accept: [412] });
        RC.setState(out, 'ready', RC.verdict(v));
      } catch (e) {
        RC.showError(out, e);
      }
    });
    return RC.section('Gate tester', h('p', { class: 'muted' }, 'Asks GET /certificates/{id}/gate and shows the verdict the API gives (inconclusive never passes).'), form, out);
  }

  /** The download of `text`, the API's answer itself: a re-serialization of the parsed
   * certificate would change it (an integer past 2^53, `100.0` written `100`). */
  function download(c, text) {
    const a = h('a', { class: 'button ghost', id: 'download', download: `certificate-${c.id}.json` }, 'Download JSON');
    a.href = URL.createObjectURL(new Blob([text], { type: 'application/json' }));
    return a;
  }

  RC.page('certificate', /^\/ui\/certificates\/([^/]+)$/, async (main, m) => {
    const id = m[1];
    const [c, portions] = await Promise.all([
      RC.api('/certificates/' + encodeURIComponent(id)),
      RC.api('/certificates/' + encodeURIComponent(id) + '/portions'),
    ]);
    // Its job says whether its rollouts are still kept (an incumbent needs them).
    const job = c.job_id ? await RC.api('/jobs/' + encodeURIComponent(c.job_id)).catch(() => null) : null;
    const meta = (c.input && c.input.metadata) || {};
    document.title = 'riskcert · certificate ' + RC.shortId(c.id);
    const stmts = statementsSection(c);
    const ports = portionsSection(c, portions.items || []);
    RC.setState(main, 'ready',
      h('div', { class: 'page-head' },
        h('h1', {}, 'Certificate ', h('span', { class: 'mono', id: 'certificate-id', data: { certificateId: c.id } }, c.id)),
        h('span', { class: 'spacer' }),
        RC.link('/ui/compare?ids=' + [c.incumbent_id, c.id].filter(Boolean).map(encodeURIComponent).join(','), 'compare…'), ' ', download(c, RC.source(c))),
      h('p', { class: 'muted' }, 'policy ', RC.policyLink(meta.policy_id), ' · env ', meta.env_id ? RC.user(meta.env_id) : '—', ' · job ', h('span', { class: 'mono' }, RC.shortId(c.job_id)),
        ' · created ', RC.time(c.created_at), ' · riskcert ', c.riskcert_version || '', c.timing ? ` · ${c.timing.total_seconds.toFixed(1)} s` : ''),
      job && job.upload_deleted_at ? h('p', { class: 'notice', id: 'upload-gone' }, `Its rollouts were deleted at ${RC.time(job.upload_deleted_at)}: the certificate stands, `
        + 'but it can no longer be the incumbent of a comparison (a job naming it is refused with 409); certify the policy’s rollouts again for one that can.') : null,
      RC.section('Headline', headline(c), (c.notes || []).length ? h('ul', { class: 'notes' }, c.notes.map(n => h('li', {}, n))) : null,
        c.value_risk.planning && (c.value_risk.planning.advice || []).length ? h('details', {}, h('summary', {}, 'what would move the bound'), h('ul', {}, c.value_risk.planning.advice.map(a => h('li', {}, a)))) : null),
      ports.sec, stmts.sec, policySection(c),
      c.comparison ? comparisonSection(c) : null,
      gateSection(c), inputSection(c), configSection(c));
    ports.draw();
    stmts.draw();
  }, 'A certificate’s address is /ui/certificates/{id}, the id a UUID as GET /certificates lists it (e.g. /ui/certificates/01a2aacd-93be-7105-980c-487e9bc4d771).');
})();
