//! The short human summary that `riskcert certify` prints.

use std::fmt::Write;

use super::CertifyArgs;
use crate::certify::Certificate;
use crate::certify::comparison::ComparisonCertificate;
use crate::certify::policy::Statement;
use crate::certify::show::{Fixed, Outward, Toward, lower, raw, sci_up, shortest, upper};

/// The serialized (lower-case) name of a config enum value.
fn name<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// `; anderson 12.3 at δ 0.0125, betting …` for a statement that combines parts, each
/// bound rounded `toward` its safe side (the statement's).
fn parts(st: &Statement, toward: Toward) -> String {
    st.parts
        .iter()
        .map(|p| {
            format!(
                "; {} {} at δ {}",
                p.method,
                Outward(p.value, 2, toward),
                shortest(p.delta)
            )
        })
        .collect()
}

/// The `comparison` lines: the incumbent (and its certificate, when known), and each
/// difference statement with its confidence.
fn comparison_lines(s: &mut String, cmp: &ComparisonCertificate, incumbent_id: Option<&str>) {
    let inc = &cmp.incumbent;
    let _ = writeln!(
        s,
        "compare  incumbent {}{} episodes (sha256 {}…), mean return {}, {} failures; candidate − incumbent mean {}",
        incumbent_id.map_or(String::new(), |id| format!("certificate {id}, ")),
        inc.episodes,
        &inc.sha256[..12.min(inc.sha256.len())],
        Fixed(inc.mean_return, 2),
        inc.failures,
        Fixed(cmp.mean_return_difference, 2)
    );
    match (
        &cmp.return_difference_lower_bound,
        &cmp.return_difference_upper_bound,
    ) {
        (Some(lo), Some(hi)) => {
            let _ = writeln!(
                s,
                "  return difference           ≥ {}, ≤ {}   (two statements, each at confidence {}; {})",
                lower(lo.value, 2),
                upper(hi.value, 2),
                lower(lo.confidence, 4),
                lo.method
            );
        }
        _ => {
            let _ = writeln!(
                s,
                "  return difference           (absent: needs --set return_range=MIN,MAX)"
            );
        }
    }
    let f = &cmp.failure_rate_difference_upper_bound;
    let _ = writeln!(
        s,
        "  failure-rate difference     ≤ {}   (empirical {:.4}; {}, confidence {})",
        upper(f.value, 4),
        f.empirical,
        f.method,
        lower(f.confidence, 4)
    );
}

/// Render the summary of a certificate.
pub fn render(cert: &Certificate, args: &CertifyArgs) -> String {
    let mut s = String::new();
    input_lines(&mut s, cert, args);
    value_lines(&mut s, cert);
    baseline_line(&mut s, cert);
    policy_lines(&mut s, cert);
    if let Some(cmp) = &cert.comparison {
        comparison_lines(&mut s, cmp, cert.incumbent_id.as_deref());
    }
    for n in &cert.notes {
        let _ = writeln!(s, "note     {n}");
    }
    let t = &cert.timing;
    let _ = writeln!(
        s,
        "timing   {:.2} s (parse {:.2}, fit {:.2}, bounds {:.2})",
        t.total_seconds, t.parse_seconds, t.fit_seconds, t.bound_seconds
    );
    if let Some(out) = &args.out {
        let _ = writeln!(s, "written  {}", out.display());
    }
    s
}

/// The title and the `input`, `test`, `config` and `assumes` lines.
fn input_lines(s: &mut String, cert: &Certificate, args: &CertifyArgs) {
    let i = &cert.input;
    let c = &cert.config;
    let _ = writeln!(
        s,
        "riskcert {} certificate ({})",
        cert.riskcert_version, cert.schema
    );
    let _ = writeln!(
        s,
        "input    {}: {:?}/{:?}, {} episodes, {} steps, obs_dim {}, act_dim {}, sha256 {}…",
        super::certify::shown(&args.validation),
        i.format,
        i.compression,
        i.episodes,
        i.steps,
        i.obs_dim,
        i.act_dim,
        &i.sha256[..12]
    );
    if let Some(t) = &i.test {
        let _ = writeln!(
            s,
            "test     {} episodes, {} steps, sha256 {}…",
            t.episodes,
            t.steps,
            &t.sha256[..12]
        );
    }
    let _ = writeln!(
        s,
        "config   preset {}, method {}, unit {}, stride {}, δ {}, δ_mc {}, seed {}, discount {}, time_limit {}",
        name(&c.preset),
        name(&c.method),
        name(&c.sample_unit),
        c.stride,
        shortest(c.delta),
        shortest(c.delta_mc),
        c.seed,
        shortest(c.discount),
        c.time_limit.map_or("none".to_string(), |t| t.to_string())
    );
    // What a gate must allow beyond i.i.d. episodes (re-probe: the summary never said, so a
    // chosen order key or the given order showed only when a gate refused).
    let _ = writeln!(s, "assumes  {}", cert.assumes.join(", "));
}

/// The value-risk headline, its candidates and stages, and the planning lines.
fn value_lines(s: &mut String, cert: &Certificate) {
    let c = &cert.config;
    let v = &cert.value_risk;
    let clip = c.loss.clip.unwrap_or(1.0);
    let _ = writeln!(
        s,
        "value    L(ρ) ≤ {} ({} raw, clip C = {}) with probability ≥ {}, method {}, unit {}{}",
        upper(v.bound, 5),
        upper(v.bound_raw, 1),
        shortest(clip),
        lower(v.confidence, 3),
        v.method,
        name(&c.sample_unit),
        if c.sample_unit == crate::certify::config::SampleUnit::Transition {
            " (assumes i.i.d. transitions)"
        } else {
            ""
        }
    );
    let _ = writeln!(
        s,
        "         by unit: episode {} raw, transition {} raw{}{}",
        upper(v.by_unit.episode * clip, 1),
        upper(v.by_unit.transition * clip, 1),
        v.train
            .map(|t| format!("; train {} raw", raw(t * clip)))
            .unwrap_or_default(),
        v.test_raw
            .map(|t| format!(", test {} raw", raw(t)))
            .unwrap_or_default()
    );
    for k in &v.candidates {
        let _ = writeln!(
            s,
            "  {} {:<9} {:>10} raw  (δ {}, δ_mc {}, n {}, empirical {} raw)",
            if k.chosen { "*" } else { " " },
            k.method,
            upper(k.bound_raw, 1),
            sci_up(k.delta, 2),
            sci_up(k.delta_mc, 2),
            k.n,
            raw(k.empirical * clip)
        );
    }
    for p in &v.portions {
        let _ = writeln!(
            s,
            "  stage {} U=[{},{}) n={} KL={:.3} ε={:.2e} B_t={} raw",
            p.index,
            p.episodes[0],
            p.episodes[1],
            p.n_bound,
            p.kl,
            p.epsilon,
            upper(p.b_t * clip, 1)
        );
    }
    let pl = &v.planning;
    let _ = writeln!(
        s,
        "planning floor {} raw at n = {} (a perfect predictor); target {} raw {}",
        raw(pl.floor_raw),
        pl.n,
        raw(pl.target_raw),
        match pl.episodes_needed {
            _ if pl.target_raw >= v.bound_raw => "is met already".into(),
            Some(e) => format!("needs ≈ {e} episodes at the measured loss"),
            None => "is below the measured loss: more episodes cannot reach it".into(),
        }
    );
    for a in &pl.advice {
        let _ = writeln!(s, "  lever  {a}");
    }
}

/// The baselines' bounds, on one line.
fn baseline_line(s: &mut String, cert: &Certificate) {
    let c = &cert.config;
    let b = &cert.baselines;
    let mut line = format!("baseline constant {} raw", upper(b.constant.bound_raw, 1));
    if let Some(x) = &b.nr_i {
        line += &format!(", NR-I {} raw", upper(x.bound_raw, 1));
    }
    if let Some(x) = &b.nr_ni {
        line += &format!(", NR-NI {} raw", upper(x.bound_raw, 1));
    }
    let networks = b.nr_i.is_some() || b.nr_ni.is_some();
    let statements = match networks {
        true => format!(
            "each a separate statement at δ = {}, network ones also at δ_mc = {}",
            shortest(c.delta),
            shortest(c.delta_mc)
        ),
        false => format!("a separate statement at δ = {}", shortest(c.delta)),
    };
    let _ = writeln!(s, "{line}   ({statements})");
}

/// The policy statements: mean return, failure rate, expected return, CVaR.
fn policy_lines(s: &mut String, cert: &Certificate) {
    let c = &cert.config;
    let p = &cert.policy;
    let _ = writeln!(
        s,
        "policy   ({} episodes; each statement at its own δ = {})",
        p.episodes,
        shortest(c.policy.delta)
    );
    let _ = writeln!(
        s,
        "  mean return                 {}",
        Fixed(p.mean_return, 2)
    );
    let f = &p.failure_rate_upper_bound;
    let _ = writeln!(
        s,
        "  failure rate                ≤ {}   ({} of {} episodes: {}; {}, confidence {})",
        upper(f.value, 4),
        p.failures,
        p.episodes,
        p.failure_definition,
        f.method,
        lower(f.confidence, 4)
    );
    match (&p.return_lower_bound, &p.return_upper_bound) {
        (Some(lo), Some(hi)) => {
            for (what, rel, r, toward) in [
                ("≥", "lower", lo, Toward::Down),
                ("≤", "upper", hi, Toward::Up),
            ] {
                let _ = writeln!(
                    s,
                    "  expected return             {what} {}   ({rel}: {}, confidence {}{})",
                    Outward(r.value, 2, toward),
                    r.method,
                    lower(r.confidence, 4),
                    parts(r, toward)
                );
            }
        }
        _ => {
            let _ = writeln!(
                s,
                "  expected return             (absent: needs --set return_range=MIN,MAX)"
            );
        }
    }
    if let Some(cv) = &p.cvar_upper_bound {
        let _ = writeln!(
            s,
            "  CVaR_{} of normalized loss  ≤ {}   (empirical {:.4}; {}, confidence {})",
            cv.alpha.unwrap_or_default(),
            upper(cv.value, 4),
            cv.empirical,
            cv.method,
            lower(cv.confidence, 4)
        );
    }
}
