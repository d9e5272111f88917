//! Query strings as ordered `(key, value)` pairs, with typed getters whose errors name the
//! parameter, and a check that nothing unknown was passed (a typo is a 400, not ignored).

use axum::extract::{FromRequestParts, RawQuery};
use axum::http::request::Parts;

use super::ApiError;

/// The decoded query pairs of a request, in order, and the keys the handler asked for (so
/// that an unknown one is answered with the known ones).
#[derive(Debug, Clone, Default)]
pub struct Params {
    /// The pairs not taken yet.
    pairs: Vec<(String, String)>,
    /// Every key a getter asked for, in order.
    asked: Vec<String>,
}

impl<S: Send + Sync> FromRequestParts<S> for Params {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let RawQuery(raw) = RawQuery::from_request_parts(parts, state)
            .await
            .map_err(|e| ApiError::BadRequest(e.to_string()))?;
        if let Some(q) = &raw {
            check_utf8(q)?;
        }
        let pairs: Vec<(String, String)> = match raw {
            Some(q) => serde_urlencoded::from_str(&q)
                .map_err(|e| ApiError::BadRequest(format!("malformed query string: {e}")))?,
            None => Vec::new(),
        };
        Ok(Params {
            pairs,
            asked: Vec::new(),
        })
    }
}

/// Every key and value of the query `q` is UTF-8 without a NUL once percent-decoded; else a
/// 400 naming the parameter. The decoder replaces such bytes with U+FFFD, so `status=%ff`
/// was answered as if the client had sent `status=�`; no id or label holds a NUL, which
/// PostgreSQL refuses in any text (a `policy_id=a%00b` filter was a 500 there).
fn check_utf8(q: &str) -> Result<(), ApiError> {
    for pair in q.split('&') {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        let text = |part: &str| {
            let bytes = percent_decoded(part);
            std::str::from_utf8(&bytes).is_ok() && !bytes.contains(&0)
        };
        if !text(key) {
            return Err(ApiError::BadRequest(format!(
                "a query parameter's name (`{}`) is not UTF-8 without NUL (%00) once percent-decoded",
                key.chars().take(64).collect::<String>()
            )));
        }
        if !text(value) {
            let key = String::from_utf8_lossy(&percent_decoded(key)).into_owned();
            return Err(ApiError::BadRequest(format!(
                "query parameter `{}`: its value is not UTF-8 without NUL (%00) once percent-decoded",
                key.chars().take(64).collect::<String>()
            )));
        }
    }
    Ok(())
}

/// A path with a NUL once percent-decoded (`/jobs/a%00b`) is a 400: no id holds one, and
/// PostgreSQL refuses it in any text, so such a lookup was a 500 there (404 on SQLite).
pub(super) async fn no_nul_in_path(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    // `%00` is the only way a NUL reaches a path (a URI holds no raw one), in any case.
    if req.uri().path().contains("%00") {
        return ApiError::BadRequest(
            "the address holds a NUL character (%00) once percent-decoded; no id or name does"
                .into(),
        )
        .into_response();
    }
    next.run(req).await
}

/// The bytes `%XX` escapes stand for, with `+` as a space (application/x-www-form-urlencoded);
/// a `%` not followed by two hex digits stays as it is.
fn percent_decoded(part: &str) -> Vec<u8> {
    let b = part.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        match (
            b[i],
            b.get(i + 1).copied().and_then(hex),
            b.get(i + 2).copied().and_then(hex),
        ) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (b'+', ..) => {
                out.push(b' ');
                i += 1;
            }
            (c, ..) => {
                out.push(c);
                i += 1;
            }
        }
    }
    out
}

/// A route that takes no query parameters: any parameter is a 400 naming it, as on the
/// routes that take some (a typo such as `DELETE /jobs/{id}?dry_run=1` must not act as if
/// it meant something).
#[derive(Debug, Clone, Copy)]
pub struct NoQuery;

impl<S: Send + Sync> FromRequestParts<S> for NoQuery {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Params::from_request_parts(parts, state).await?.finish()?;
        Ok(NoQuery)
    }
}

impl Params {
    /// Remove and return the one value of `key`. A parameter given more than once is a 400:
    /// which of two values counts would be a guess (one reader takes the first, another the
    /// last), and a gate's target or a listing's filter must not be that. Only
    /// [`Params::take_all`]'s parameters repeat.
    pub fn take(&mut self, key: &str) -> Result<Option<String>, ApiError> {
        let mut values = self.take_all(key);
        if values.len() > 1 {
            return Err(ApiError::BadRequest(format!(
                "query parameter `{key}` is given more than once; give it once"
            )));
        }
        Ok(values.pop())
    }

    /// Remove and return every value of the repeatable parameter `key`, in order.
    pub fn take_all(&mut self, key: &str) -> Vec<String> {
        if !self.asked.iter().any(|a| a == key) {
            self.asked.push(key.to_string());
        }
        let mut values = Vec::new();
        self.pairs.retain(|(k, v)| {
            if k == key {
                values.push(v.clone());
                false
            } else {
                true
            }
        });
        values
    }

    /// Every parameter not taken, as settings (`loss.clip=500000`), each given once, key and
    /// value trimmed as the CLI trims them ([`crate::certify::config::setting_pair`]).
    pub fn settings(self) -> Result<Vec<(String, String)>, ApiError> {
        let pairs: Vec<(String, String)> = self
            .pairs
            .iter()
            .map(|(k, v)| crate::certify::config::setting_pair(k, v))
            .collect();
        let mut seen = std::collections::HashSet::new();
        if let Some((k, _)) = pairs.iter().find(|(k, _)| !seen.insert(k.as_str())) {
            return Err(ApiError::BadRequest(format!(
                "setting `{k}` is given more than once in the query; give it once"
            )));
        }
        Ok(pairs)
    }

    /// An integer in `[lo, hi]`.
    pub fn int(&mut self, key: &str, lo: i64, hi: i64) -> Result<Option<i64>, ApiError> {
        self.take(key)?
            .map(|v| match v.parse::<i64>() {
                Ok(n) if (lo..=hi).contains(&n) => Ok(n),
                _ => Err(ApiError::BadRequest(format!(
                    "query parameter `{key}` must be an integer in [{lo}, {hi}], got `{v}`"
                ))),
            })
            .transpose()
    }

    /// `true`/`false` (also `1`/`0`), given at most once.
    pub fn bool(&mut self, key: &str) -> Result<Option<bool>, ApiError> {
        self.take(key)?
            .map(|v| match v.as_str() {
                "true" | "1" => Ok(true),
                "false" | "0" => Ok(false),
                _ => Err(ApiError::BadRequest(format!(
                    "query parameter `{key}` must be true or false (or 1 or 0), got `{v}`"
                ))),
            })
            .transpose()
    }

    /// Fail on any parameter not taken, naming the route's parameters (and the closest one).
    pub fn finish(self) -> Result<(), ApiError> {
        match self.pairs.first() {
            None => Ok(()),
            Some((k, _)) => {
                let asked = &self.asked;
                if asked.is_empty() {
                    return Err(ApiError::BadRequest(format!(
                        "unknown query parameter `{k}`; this route takes no query parameters"
                    )));
                }
                let hint = crate::certify::config::closest(k, asked)
                    .map_or_else(String::new, |c| format!("did you mean `{c}`? "));
                Err(ApiError::BadRequest(format!(
                    "unknown query parameter `{k}`; {hint}this route takes {}",
                    asked
                        .iter()
                        .map(|a| format!("`{a}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(pairs: &[(&str, &str)]) -> Params {
        Params {
            pairs: pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
            asked: Vec::new(),
        }
    }

    /// The service reads `method=%20nr-i` as the CLI reads `--set "method= nr-i"` (probe: the
    /// CLI trimmed, the service answered 422), and a key repeated with a space is still a key
    /// given twice.
    #[test]
    fn settings_are_trimmed_as_the_cli_trims_them() {
        let cli = crate::certify::config::ConfigSources::default()
            .with_sets([" method = nr-i ", "loss.clip=\t5"])
            .unwrap()
            .sets;
        let query = params(&[(" method ", " nr-i"), ("loss.clip", "\t5")]).settings();
        assert_eq!(query.unwrap(), cli);
        assert_eq!(cli[0], ("method".to_string(), "nr-i".to_string()));
        let twice = params(&[("delta", "0.05"), (" delta", "0.5")]).settings();
        assert!(
            matches!(&twice, Err(ApiError::BadRequest(m)) if m.contains("`delta` is given more than once")),
            "{twice:?}"
        );
    }
}
