//! The layering of design.md, checked on the sources: only `store` names sqlx, only `api`
//! names axum (and tower-http), only `fit` names burn; the synchronous layers (`bounds`,
//! `rollout`, `ingest`, `fit`, `certify`) name no async runtime.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Code lines (comments dropped) of every source file, with the path relative to `src/`.
fn sources() -> Vec<(String, Vec<String>)> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files
        .into_iter()
        .map(|p| {
            let rel = p
                .strip_prefix(&src)
                .unwrap()
                .to_string_lossy()
                .replace('\\', "/");
            let code = std::fs::read_to_string(&p)
                .unwrap()
                .lines()
                .map(|l| l.split("//").next().unwrap_or_default().to_string())
                .collect();
            (rel, code)
        })
        .collect()
}

/// `crate` may be named only in files under one of `allowed` (prefixes of `src/` paths).
fn only_in(crate_name: &str, allowed: &[&str]) -> Vec<String> {
    let needles = [format!("{crate_name}::"), format!("use {crate_name}")];
    let mut bad = Vec::new();
    for (file, lines) in sources() {
        if allowed.iter().any(|a| file.starts_with(a)) {
            continue;
        }
        for (i, l) in lines.iter().enumerate() {
            let named = needles.iter().any(|n| {
                l.match_indices(n.as_str()).any(|(at, _)| {
                    // A whole identifier: not `my_sqlx::` or `tower_http_x`.
                    !l[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_')
                })
            });
            if named {
                bad.push(format!("src/{file}:{}: {}", i + 1, l.trim()));
            }
        }
    }
    bad
}

#[test]
fn each_framework_is_named_by_one_layer() {
    // Not vacuous: with no allowed place, each framework is found where it is used.
    for name in ["sqlx", "axum", "tower_http", "burn", "gemm"] {
        assert!(
            !only_in(name, &[]).is_empty(),
            "the scan does not see {name} at all"
        );
    }
    let mut bad = Vec::new();
    bad.extend(only_in("sqlx", &["store/"]));
    bad.extend(only_in("axum", &["api/"]));
    bad.extend(only_in("tower_http", &["api/"]));
    bad.extend(only_in("burn", &["fit/"]));
    // The network's matrix products are `fit`'s too (`fit::lrt`, beside burn).
    bad.extend(only_in("gemm", &["fit/"]));
    let sync_layers = ["bounds.rs", "rollout.rs", "ingest/", "fit/", "certify/"];
    for (file, lines) in sources() {
        if sync_layers.iter().any(|s| file.starts_with(s)) {
            for (i, l) in lines.iter().enumerate() {
                if l.contains("tokio::") || l.contains("async fn") || l.contains(".await") {
                    bad.push(format!(
                        "src/{file}:{}: async in a synchronous layer: {}",
                        i + 1,
                        l.trim()
                    ));
                }
            }
        }
    }
    assert!(bad.is_empty(), "layering violations:\n{}", bad.join("\n"));
}

/// `unsafe` (denied crate-wide) is allowed in two places: `fit::lrt::matmul`, the call of
/// `gemm::gemm`, behind its bounds checks, and `app::private_umask`'s `umask(077)`, which
/// takes an integer and touches no memory.
#[test]
fn unsafe_code_is_only_the_matrix_product_and_umask_calls() {
    let mut places = Vec::new();
    for (file, lines) in sources() {
        for (i, l) in lines.iter().enumerate() {
            let code = l.split("//").next().unwrap_or("");
            if code.contains("unsafe {")
                || code.contains("unsafe fn")
                || code.contains("unsafe impl")
            {
                places.push(format!("src/{file}:{}", i + 1));
            }
        }
    }
    assert_eq!(places.len(), 2, "unsafe code at: {places:?}");
    assert!(places[0].starts_with("src/app.rs:"), "{places:?}");
    assert!(places[1].starts_with("src/fit/lrt.rs:"), "{places:?}");
    let app =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/app.rs")).unwrap();
    let at: usize = places[0]["src/app.rs:".len()..].parse().unwrap();
    assert!(
        app.lines()
            .nth(at)
            .is_some_and(|l| l.trim() == "libc::umask(0o077);"),
        "the unsafe block of src/app.rs holds only umask(077)"
    );
}
