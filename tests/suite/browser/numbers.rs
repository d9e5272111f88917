//! The dashboard's number formats, mirrored from `app.js`, and the check that every number a
//! page shows (each `data-field` element) is the API's, formatted as the page formats it,
//! bounds rounded away from what they state.

use serde_json::{Value, json};

use super::webdriver::Browser;

/// `x` grouped by thousands with commas, as `app.js` `group` does.
pub(super) fn group(n: i64) -> String {
    let digits = n.unsigned_abs().to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    if n < 0 { format!("-{out}") } else { out }
}

/// JavaScript's `x.toPrecision(4)` for 1e-6 ≤ |x| < 1e4 (the range the pages use it in).
pub(super) fn to_precision4(x: f64) -> String {
    to_precision(x, 4)
}

/// JavaScript's `x.toPrecision(digits)` for 1e-6 ≤ |x| < 10^digits (fixed notation).
pub(super) fn to_precision(x: f64, digits: i32) -> String {
    let e: i32 = format!("{x:.*e}", (digits - 1) as usize)
        .split('e')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        (-6..digits).contains(&e),
        "{x} is outside to_precision's range"
    );
    format!("{x:.*}", (digits - 1 - e) as usize)
}

/// JavaScript's `x.toPrecision(4)` for |x| ≥ 1e15 ("6.823e+24").
pub(super) fn to_precision4_exp(x: f64) -> String {
    let s = format!("{x:.3e}");
    match s.split_once('e') {
        Some((m, e)) if !e.starts_with('-') => format!("{m}e+{e}"),
        _ => s,
    }
}

/// The number a page's text shows ("445,602" → 445602).
pub(super) fn shown_number(text: &str) -> f64 {
    text.replace(',', "").parse().unwrap()
}

/// `RC.num(x, kind)` of `app.js`: `RC.fmt[kind](x)` (unit, raw, p, ret, int), or for a kind
/// ending in `+` (`-`) that format rounded up (down) by one unit of its last digit where
/// nearest rounding would show a number below (above) `x`.
pub(super) fn page_format(kind: &str, x: f64) -> String {
    if let Some((base, up)) = kind
        .strip_suffix('+')
        .map(|b| (b, true))
        .or_else(|| kind.strip_suffix('-').map(|b| (b, false)))
    {
        let mut s = page_format(base, x);
        // One unit of the last digit of `x` (not of its rounded value, a decade up).
        let step = match base {
            "unit" => 1e-4,
            "p" if x != 0.0 && x.abs() < 1e-4 => 10f64.powi(x.abs().log10().floor() as i32 - 2),
            "p" => 1e-5,
            "ret" if x != 0.0 && x.abs() < 10.0 => 10f64.powi(x.abs().log10().floor() as i32 - 2),
            "ret" => 0.1,
            "raw" if (100.0..1e15).contains(&x.abs()) => 1.0,
            "raw" => 10f64.powi(x.abs().log10().floor() as i32 - 3),
            other => panic!("no directed format {other}"),
        };
        for _ in 0..3 {
            let v = shown_number(&s);
            if (up && v >= x) || (!up && v <= x) {
                break;
            }
            // In exponent form the text's mantissa steps (near ±1.8e308 the value cannot).
            s = match s.split_once('e') {
                Some((m, e)) => {
                    let digits = m.split_once('.').map_or(0, |(_, f)| f.len());
                    let unit = 10f64.powi(-(digits as i32));
                    let m: f64 = m.parse().unwrap();
                    format!("{:.digits$}e{e}", if up { m + unit } else { m - unit })
                }
                None => page_format(base, if up { v + step } else { v - step }),
            };
        }
        // No "-0.0": a zero is shown unsigned.
        if s.starts_with('-') && shown_number(&s) == 0.0 {
            s.remove(0);
        }
        return s;
    }
    let js_round = |x: f64| (x + 0.5).floor() as i64;
    match kind {
        "unit" => format!("{x:.4}"),
        "raw" if x.abs() >= 1e15 => to_precision4_exp(x),
        "raw" if x.abs() >= 100.0 => group(js_round(x)),
        "raw" => to_precision4(x),
        // `x.toExponential(2)` ("1.00e-10", "9.99e-5").
        "p" if x != 0.0 && x.abs() < 1e-4 => format!("{x:.2e}"),
        "p" => {
            let s = format!("{x:.5}");
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        }
        "ret" if x != 0.0 && x.abs() < 10.0 => to_precision(x, 3),
        "ret" => format!("{x:.1}"),
        "int" => group(js_round(x)),
        other => panic!("unknown format {other}"),
    }
}

/// The value at a dotted JSON path (`a.b.0.c`).
pub(super) fn at<'v>(v: &'v Value, path: &str) -> &'v Value {
    path.split('.').fold(v, |v, k| match k.parse::<usize>() {
        Ok(i) if v.is_array() => &v[i],
        _ => &v[k],
    })
}

/// The side a statement at JSON `path` bounds, as its format must round: `'+'` for an upper
/// bound (`…bound`, `…bound_raw`, `….upper_bound.value`), `'-'` for a lower bound or a
/// confidence; `None` for a measured number (empirical, test risk, mean return, counts).
pub(super) fn bound_side(path: &str) -> Option<char> {
    let mut segments = path.rsplit('.');
    let last = segments.next().unwrap_or_default();
    let parent = segments.next().unwrap_or_default();
    match last {
        "bound" | "bound_raw" => Some('+'),
        "confidence" => Some('-'),
        "value" if parent.ends_with("upper_bound") => Some('+'),
        "value" if parent.ends_with("lower_bound") => Some('-'),
        _ => None,
    }
}

/// Every `[data-field]` number of the page agrees with `doc` (the JSON the page read):
/// its `data-value` is the JSON number, its text is that number in the page's format (a
/// bound's format rounding away from what it states: [`bound_side`]), and a field shown as
/// absent ("—") is absent or null in the JSON. Returns the fields checked.
pub(super) fn check_fields(b: &Browser<'_>, scope: &str, doc: &Value) -> Vec<String> {
    let fields = b.js(
        "return [...document.querySelectorAll(arguments[0] + ' [data-field]')].map(e => ({ \
           field: e.dataset.field, value: e.dataset.value ?? null, format: e.dataset.format ?? 'text', \
           text: (e.childNodes[0] && e.childNodes[0].textContent) || '' }))",
        json!([scope]),
    );
    let mut checked = Vec::new();
    for f in fields.as_array().unwrap() {
        let path = f["field"].as_str().unwrap();
        let want = at(doc, path);
        let text = f["text"].as_str().unwrap();
        match f["format"].as_str().unwrap() {
            "none" => assert!(
                want.is_null() && text == "—",
                "{path}: shown as absent ({text}) but the API gives {want}"
            ),
            "text" => assert_eq!(Some(text), want.as_str(), "{path}"),
            kind => {
                let shown: f64 = f["value"].as_str().unwrap().parse().unwrap();
                let api = want
                    .as_f64()
                    .unwrap_or_else(|| panic!("{path}: the API gives {want}"));
                assert_eq!(shown, api, "{path}: data-value differs from the API");
                assert_eq!(text, page_format(kind, api), "{path}: shown as {text}");
                if let Some(side) = bound_side(path) {
                    assert!(
                        kind.ends_with(side),
                        "{path}: a bound shown in format {kind}, not rounded towards {side}"
                    );
                }
                // A bound shown never states more than the certificate: an upper bound is
                // not shown below its value, a lower bound (or confidence) not above.
                if kind.ends_with('+') {
                    assert!(shown_number(text) >= api, "{path}: {text} < {api}");
                } else if kind.ends_with('-') {
                    assert!(shown_number(text) <= api, "{path}: {text} > {api}");
                }
            }
        }
        checked.push(path.to_string());
    }
    checked
}

// ---------------------------------------------------------------- the tests
