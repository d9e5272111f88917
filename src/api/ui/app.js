// The dashboard's core: the JSON API client (bearer token from sessionStorage, a prompt on
// 401), a small DOM builder (text only: no innerHTML anywhere), number formats (the browser
// tests replicate them, so keep them simple and documented), the page router and the nav.
'use strict';
(() => {
const RC = (window.RC = {});
const TOKEN_KEY = 'riskcert-token';

// ---------------------------------------------------------------- DOM

/** h('div', {class: 'x', data: {field: 'a'}}, child, 'text', [more]) → an Element. */
RC.h = function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === 'data') for (const [dk, dv] of Object.entries(v)) el.dataset[dk] = String(dv);
    else if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else if (k === 'class') el.className = v;
    else el.setAttribute(k, v === true ? '' : String(v));
  }
  RC.append(el, children);
  return el;
};
RC.append = function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
};
RC.clear = el => { while (el.firstChild) el.removeChild(el.firstChild); return el; };
RC.main = () => document.getElementById('main');
RC.link = (href, ...children) => RC.h('a', { href }, ...children);
RC.certLink = id => RC.h('a', { href: '/ui/certificates/' + encodeURIComponent(id), class: 'mono' }, RC.shortId(id));
/** A string a submitter chose (policy or env id), isolated (`<bdi>`): a direction override
 * in it cannot reorder the text after it, and a long one may wrap anywhere. */
RC.user = s => RC.h('bdi', {}, s);
/** Plain-text isolation for places without elements (the document title). */
RC.userText = s => '\u2068' + s + '\u2069';
RC.policyLink = p => (p ? RC.h('a', { href: '/ui/policies/' + encodeURIComponent(p) }, RC.user(p)) : RC.h('span', { class: 'muted' }, '—'));
RC.shortId = id => (id ? (String(id).length > 16 ? String(id).slice(0, 8) + '…' + String(id).slice(-6) : String(id)) : '—');

/** A page's states: loading, empty (with a message), error (with the API's message). */
RC.setState = function setState(el, state, ...content) {
  el.dataset.state = state;
  RC.clear(el);
  const cls = { loading: 'loading', empty: 'empty', error: 'error' }[state];
  if (cls) el.append(RC.h('p', { class: cls, role: state === 'error' ? 'alert' : null }, ...content));
  else RC.append(el, content);
};
RC.showError = (el, e) => RC.setState(el, 'error', e && e.message ? e.message : String(e));

// ---------------------------------------------------------------- numbers
// unit: a [0,1]-scale bound, 4 decimals. raw: 100 ≤ |x| < 1e15 rounded and grouped
// ("145,959"), else 4 significant digits ("6.823e+24"). p: a probability, 5 decimals without
// trailing zeros, or below 10⁻⁴ 3 significant digits in exponent form ("1.00e-10", "9.99e-5":
// a δ of 1e-10 is not shown as 0, nor one just below 10⁻⁴ as "0.0001"). ret: a return, 1
// decimal from 10 in magnitude on, else 3 significant digits
// (a bound of 0.005213 is not shown as the 0.1 above its range). int: grouped. pct: a share
// as a percentage.
const group = s => s.replace(/\B(?=(\d{3})+(?!\d))/g, ',');
const grouped = x => Math.abs(x) >= 100 && Math.abs(x) < 1e15;
const small = x => x !== 0 && Math.abs(x) < 10;
RC.fmt = {
  unit: x => x.toFixed(4),
  raw: x => (grouped(x) ? group(String(Math.round(x))) : x.toPrecision(4)),
  p: x => (x !== 0 && Math.abs(x) < 1e-4 ? x.toExponential(2) : String(Number(x.toFixed(5)))),
  ret: x => (small(x) ? x.toPrecision(3) : x.toFixed(1)),
  int: x => group(String(Math.round(x))),
  pct: x => (100 * x).toFixed(1) + ' %',
};
/** One unit of the last digit format `kind` shows of `v`. */
const lastDigit = {
  unit: () => 1e-4, p: v => (v !== 0 && Math.abs(v) < 1e-4 ? 10 ** (Math.floor(Math.log10(Math.abs(v))) - 2) : 1e-5),
  ret: v => (small(v) ? 10 ** (Math.floor(Math.log10(Math.abs(v))) - 2) : 0.1),
  raw: v => (grouped(v) ? 1 : 10 ** (Math.floor(Math.log10(Math.abs(v) || 1)) - 3)),
};
/**
 * `x` in format `base`, rounded towards `side` ('+': up, '-': down) where nearest rounding
 * would state more than `x`: an upper bound is never shown below its value, a lower bound
 * (or a confidence) never above, so a gate at the number shown agrees with the page. The
 * comparison is of doubles, as the gate compares them.
 */
function directed(x, base, side) {
  let s = RC.fmt[base](x);
  // The last digit of `x` itself: that of a value rounded across a decade (0.99995 shown
  // as 1.000) is one digit short.
  const step = lastDigit[base](x);
  for (let i = 0; i < 3; i++) {
    const v = Number(s.replace(/,/g, ''));
    if (side === '+' ? v >= x : v <= x) break;
    s = s.includes('e') ? stepMantissa(s, side) : RC.fmt[base](side === '+' ? v + step : v - step);
  }
  return /^-0(\.0*)?$/.test(s) ? s.slice(1) : s;
}
/**
 * `s` in exponent form ("1.798e+308", "1.00e-10") one unit of its mantissa's last digit up
 * ('+') or down: the value stepped by one unit of its last digit, in the text itself, so
 * that a bound near ±1.8e308 (where "1.798e+308" is already past the doubles) is shown as
 * "1.797e+308" instead of as the infinity its nearest rounding reads as.
 */
function stepMantissa(s, side) {
  const [m, e] = s.split('e');
  const digits = (m.split('.')[1] || '').length;
  return (Number(m) + (side === '+' ? 1 : -1) * 10 ** -digits).toFixed(digits) + 'e' + e;
}
/**
 * The number `x` in format `kind`, or "—" when absent. A kind ending in `+` is an upper
 * bound (shown rounded up), in `-` a lower bound or a confidence (shown rounded down).
 */
RC.num = function num(x, kind) {
  // An integer past 2^53 (a seed), kept exact by RC.parse: its own digits, grouped.
  if (typeof x === 'bigint') return kind === 'int' ? group(x.toString()) : RC.num(Number(x), kind);
  if (!(typeof x === 'number' && Number.isFinite(x))) return '—';
  const side = kind.slice(-1);
  return side === '+' || side === '-' ? directed(x, kind.slice(0, -1), side) : RC.fmt[kind](x);
};
/**
 * A number with its provenance, for readers and the browser tests: data-field is the JSON
 * path it was read from, data-value the JSON number itself, data-format the format.
 */
RC.field = function field(path, x, kind, suffix) {
  const known = (typeof x === 'number' && Number.isFinite(x)) || typeof x === 'bigint';
  return RC.h('span', {
    class: 'num',
    data: known ? { field: path, value: String(x), format: kind } : { field: path, format: 'none' },
  }, RC.num(x, kind), suffix ? RC.h('span', { class: 'unit' }, suffix) : null);
};
/** "3 min 4 s" from milliseconds. */
RC.duration = function duration(ms) {
  if (!(ms >= 0)) return '—';
  const s = Math.round(ms / 1000);
  if (s < 60) return s + ' s';
  if (s < 3600) return Math.floor(s / 60) + ' min ' + (s % 60) + ' s';
  return Math.floor(s / 3600) + ' h ' + Math.floor((s % 3600) / 60) + ' min';
};
/** An RFC 3339 time as "2026-12-15 09:06:02 UTC". */
RC.time = t => (t ? String(t).replace('T', ' ').replace(/\.\d+Z$/, ' UTC').replace(/Z$/, ' UTC') : '—');

// ---------------------------------------------------------------- API

RC.token = () => sessionStorage.getItem(TOKEN_KEY);
/** Whether `t` can be a bearer token: visible ASCII only (RFC 6750's b64token is narrower
 * still). Anything else cannot go into an `Authorization` header at all (fetch refuses a
 * header outside ISO-8859-1), and a pasted smart quote or non-breaking space is a typo. */
RC.tokenOk = t => /^[\x21-\x7e]+$/.test(t);
const BAD_TOKEN = 'this token contains characters a bearer token cannot have (a bearer token is visible ASCII: letters, digits and punctuation, no spaces)';

/**
 * `text` parsed as JSON, with every integer that is not a safe one (a seed past 2^53) kept
 * exact as a BigInt from its source text: a double would change its last digits. Where the
 * browser gives the reviver no source text, the double stands.
 */
RC.parse = text => JSON.parse(text, (k, v, ctx) => (
  typeof v === 'number' && !Number.isSafeInteger(v) && ctx && /^-?\d+$/.test(ctx.source) ? BigInt(ctx.source) : v));
/** `v` as JSON text; a BigInt from RC.parse as its digits. */
RC.json = v => JSON.stringify(v, (k, x) => (typeof x === 'bigint' ? JSON.rawJSON(x.toString()) : x));
// (JSON.rawJSON came with the reviver's source text: where one is missing, no BigInt arises.)
/** The API's answer text each parsed body was read from (the JSON download is those bytes). */
const sources = new WeakMap();
RC.source = body => sources.get(body);

/** An answer other than 2xx: `status` and the problem's `detail` (status 0: no answer). */
class ApiFail extends Error {
  constructor(status, detail, body) {
    super(status ? `${status}: ${detail}` : detail);
    this.status = status;
    this.body = body;
  }
}
RC.ApiFail = ApiFail;

/**
 * Fetch `path` from this origin's API and parse its JSON. A 401 opens the token prompt
 * (the page reloads its data once a token is entered); any other error carries the API's
 * problem detail. `accept` lists statuses that are answers, not errors (412 for gates).
 */
RC.api = async function api(path, { method = 'GET', accept = [] } = {}) {
  const headers = { Accept: 'application/json' };
  const t = RC.token();
  if (t && !RC.tokenOk(t)) {
    // Stored before the prompt checked tokens: fetch would refuse the header, which reads as
    // an unreachable server. Forget it and ask again.
    sessionStorage.removeItem(TOKEN_KEY);
    RC.askToken('The stored token was forgotten: ' + BAD_TOKEN + '.');
    throw new ApiFail(0, 'the stored token was forgotten: ' + BAD_TOKEN);
  }
  if (t) headers.Authorization = 'Bearer ' + t;
  let r;
  try {
    r = await fetch(path, { method, headers, cache: 'no-store', credentials: 'omit' });
  } catch (e) {
    throw new ApiFail(0, 'the server cannot be reached (' + e.message + ')');
  }
  const text = await r.text();
  let body = null;
  try { body = text ? RC.parse(text) : null; } catch (_) { body = null; }
  if (body && typeof body === 'object') sources.set(body, text);
  if (r.ok || accept.includes(r.status)) return body;
  const detail = (body && (body.detail || body.title)) || r.statusText || 'error';
  if (r.status === 401) {
    RC.askToken(t ? 'The token was not accepted; enter another one.' : 'This server needs a bearer token to show its data.');
  }
  throw new ApiFail(r.status, detail, body);
};

/** Every page of a listing (following next_cursor), at most `max` items. */
RC.all = async function all(path, max = 2000) {
  const items = [];
  let url = path + (path.includes('?') ? '&' : '?') + 'limit=500';
  for (;;) {
    const page = await RC.api(url);
    items.push(...page.items);
    if (!page.next_cursor || items.length >= max) return items;
    url = path + (path.includes('?') ? '&' : '?') + 'limit=500&cursor=' + encodeURIComponent(page.next_cursor);
  }
};

/** `fn` over `items` with at most `n` calls in flight; results in order. */
RC.mapLimit = async function mapLimit(items, n, fn) {
  const out = new Array(items.length);
  let next = 0;
  const worker = async () => { while (next < items.length) { const i = next++; out[i] = await fn(items[i], i); } };
  await Promise.all(Array.from({ length: Math.min(n, items.length) }, worker));
  return out;
};

// ---------------------------------------------------------------- token prompt

RC.askToken = function askToken(reason) {
  const form = document.getElementById('token-form');
  document.getElementById('token-reason').textContent = reason || 'Enter a bearer token.';
  form.hidden = false;
  document.getElementById('token-input').focus();
};
function setupToken() {
  const form = document.getElementById('token-form');
  form.addEventListener('submit', ev => {
    ev.preventDefault();
    const v = document.getElementById('token-input').value.trim();
    document.getElementById('token-input').value = '';
    if (v && !RC.tokenOk(v)) {
      // Refused here, at once: sent, it would fail as "the server cannot be reached".
      RC.askToken('Not used: ' + BAD_TOKEN + '. Nothing was stored; enter the token again.');
      return;
    }
    if (v) sessionStorage.setItem(TOKEN_KEY, v);
    form.hidden = true;
    RC.render();
  });
  document.getElementById('token-clear').addEventListener('click', () => {
    sessionStorage.removeItem(TOKEN_KEY);
    document.getElementById('token-input').value = '';
    RC.askToken('Token forgotten. Enter one to load data from a server that needs it.');
  });
  document.getElementById('token-button').addEventListener('click', () => {
    if (form.hidden) RC.askToken(RC.token() ? 'A token is in use; enter another to replace it.' : 'Enter a bearer token (only needed if the server asks for one).');
    else form.hidden = true;
  });
}

// ---------------------------------------------------------------- pages

const pages = [];
/** Register a page: `pattern` matched against the path, `render(main, match, params)`;
 * `address`, for a page whose path holds an id, says what its address looks like. */
RC.page = (name, pattern, render, address) => pages.push({ name, pattern, render, address });

let stops = [];
/** Run `fn` now and every `ms` while the page is shown (stopped on a re-render or once `fn`
 * throws: the caller reports its own refresh errors). */
RC.every = function every(ms, fn) {
  let stopped = false;
  let timer = null;
  stops.push(() => { stopped = true; clearTimeout(timer); });
  const tick = async () => {
    if (stopped) return;
    await fn();
    if (!stopped) timer = setTimeout(tick, ms);
  };
  return tick();
};

RC.render = async function render() {
  for (const stop of stops) stop();
  stops = [];
  // Matched still encoded, so that an id holding `/` (`team%2Fppo`) stays one segment; each
  // captured segment is then decoded whole (decodeURIComponent: `%2F`, `%40`, `%3A` too).
  // Only `/ui/` keeps its slash: the server routes no other page address with a trailing
  // one (`/ui/jobs/` is its 404), so neither does the page.
  const path = location.pathname === '/ui/' ? '/ui' : location.pathname;
  const params = new URLSearchParams(location.search);
  const main = RC.main();
  const p = match(path);
  if (!p) {
    // The address without its trailing slash, where that is a page: the likely meaning.
    const bare = location.pathname.replace(/\/+$/, '');
    const meant = bare !== location.pathname && match(bare) ? RC.link(bare + location.search, 'Did you mean ' + bare + '?') : null;
    RC.setState(main, 'error', 'No dashboard page at ' + location.pathname + '. ', meant, meant ? ' ' : null, RC.link('/ui/', 'Go to the jobs.'));
    return;
  }
  document.body.dataset.page = p.name;
  for (const a of document.querySelectorAll('#nav a')) a.classList.toggle('active', a.dataset.nav === p.name || (p.name === 'certificate' && a.dataset.nav === 'certificates') || (p.name === 'policy' && a.dataset.nav === 'policies'));
  RC.setState(main, 'loading', 'Loading…');
  try {
    const m = p.raw.map((g, i) => (i === 0 || g === undefined ? g : decodeSegment(g, p.address)));
    await p.render(main, m, params);
  } catch (e) {
    RC.showError(main, e);
  }
};
/** The page whose pattern `path` matches, with the match (`raw`), or null. */
function match(path) {
  for (const p of pages) {
    const raw = path.match(p.pattern);
    if (raw) return Object.assign({ raw }, p);
  }
  return null;
}
/** A path segment decoded; a malformed escape (`%E0%A4%A`: a `%` without two hex digits, or
 * bytes that are not UTF-8) named, with what the page's address looks like, rather than the
 * bare "URI malformed" of decodeURIComponent. */
function decodeSegment(g, address) {
  try {
    return decodeURIComponent(g);
  } catch (_) {
    throw new Error(`This address cannot be decoded: its part “${g}” is not valid percent-encoding `
      + '(each % must start two hex digits, and together they must spell UTF-8). ' + (address ? address : ''));
  }
}

/**
 * Links between the pages of a listing: "newest" when `params` holds a cursor, "older" when
 * the API's `page` has a next one (its `next_cursor`, kept in this page's URL). Each link is
 * the page's URL as it is now with the cursor changed: a page that keeps state in its URL
 * after rendering (the listing's ticks, `ids=`) calls RC.syncPagers, and the state pages on.
 */
RC.pager = function pager(page, params) {
  const link = (cursor, text) => pagerHref(RC.link('', text), cursor);
  const links = [params.get('cursor') ? link('', '← newest') : null, page.next_cursor ? link(page.next_cursor, 'older →') : null].filter(Boolean);
  return links.length ? RC.h('nav', { class: 'pager', 'aria-label': 'pages' }, links.map((l, i) => [i ? ' · ' : '', l])) : null;
};
/** `a` pointing at this page's current URL with `cursor` (none when empty); the cursor kept
 * on the link for RC.syncPagers. */
function pagerHref(a, cursor) {
  const q = new URLSearchParams(location.search);
  if (cursor) q.set('cursor', cursor); else q.delete('cursor');
  const s = q.toString();
  a.dataset.cursor = cursor;
  a.setAttribute('href', location.pathname + (s ? '?' + s : ''));
  return a;
}
/** Point every pager link at the page's URL as it is now (after a history.replaceState). */
RC.syncPagers = () => { for (const a of document.querySelectorAll('nav.pager a[data-cursor]')) pagerHref(a, a.dataset.cursor); };
/** `path` with the `cursor` of `params`, if any, for the API. */
RC.withCursor = (path, params) => (params.get('cursor') ? path + (path.includes('?') ? '&' : '?') + 'cursor=' + encodeURIComponent(params.get('cursor')) : path);

/** A titled section: h2 + optional note + content. */
RC.section = (title, ...content) => RC.h('section', { class: 'card' }, RC.h('h2', {}, title), ...content);
/** A table from header labels and rows of cells. */
RC.table = (head, rows, attrs) => RC.h('table', attrs || {},
  RC.h('thead', {}, RC.h('tr', {}, head.map(x => RC.h('th', {}, x)))),
  RC.h('tbody', {}, rows));
/** A definition list from [label, value] pairs. */
RC.dl = pairs => RC.h('dl', { class: 'kv' }, pairs.filter(Boolean).map(([k, v]) => [RC.h('dt', {}, k), RC.h('dd', {}, v)]));

document.addEventListener('DOMContentLoaded', () => {
  setupToken();
  RC.render();
});
})();
