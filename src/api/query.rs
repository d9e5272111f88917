//! Query strings as ordered `(key, value)` pairs, with typed getters whose errors name the
//! parameter, and a check that nothing unknown was passed (a typo is a 400, not ignored).

use axum::extract::{FromRequestParts, RawQuery};
use axum::http::request::Parts;

use super::ApiError;

/// The decoded query pairs of a request, in order.
#[derive(Debug, Clone, Default)]
pub struct Params(pub Vec<(String, String)>);

impl<S: Send + Sync> FromRequestParts<S> for Params {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let RawQuery(raw) = RawQuery::from_request_parts(parts, state)
            .await
            .map_err(|e| ApiError::BadRequest(e.to_string()))?;
        let pairs: Vec<(String, String)> = match raw {
            Some(q) => serde_urlencoded::from_str(&q)
                .map_err(|e| ApiError::BadRequest(format!("malformed query string: {e}")))?,
            None => Vec::new(),
        };
        Ok(Params(pairs))
    }
}

impl Params {
    /// Remove and return the last value of `key`.
    pub fn take(&mut self, key: &str) -> Option<String> {
        let mut found = None;
        self.0.retain(|(k, v)| {
            if k == key {
                found = Some(v.clone());
                false
            } else {
                true
            }
        });
        found
    }

    /// An integer in `[lo, hi]`.
    pub fn int(&mut self, key: &str, lo: i64, hi: i64) -> Result<Option<i64>, ApiError> {
        self.take(key)
            .map(|v| match v.parse::<i64>() {
                Ok(n) if (lo..=hi).contains(&n) => Ok(n),
                _ => Err(ApiError::BadRequest(format!(
                    "query parameter `{key}` must be an integer in [{lo}, {hi}], got `{v}`"
                ))),
            })
            .transpose()
    }

    /// Remove and return the one value of `key`; given more than once, a 400 (for parameters
    /// whose repeats would otherwise decide silently, such as a gate's target).
    pub fn single(&mut self, key: &str) -> Result<Option<String>, ApiError> {
        if self.0.iter().filter(|(k, _)| k == key).count() > 1 {
            return Err(ApiError::BadRequest(format!(
                "query parameter `{key}` is given more than once; give it once"
            )));
        }
        Ok(self.take(key))
    }

    /// `true`/`false` (also `1`/`0`), given at most once ([`Params::single`]).
    pub fn bool(&mut self, key: &str) -> Result<Option<bool>, ApiError> {
        self.single(key)?
            .map(|v| match v.as_str() {
                "true" | "1" => Ok(true),
                "false" | "0" => Ok(false),
                _ => Err(ApiError::BadRequest(format!(
                    "query parameter `{key}` must be true or false, got `{v}`"
                ))),
            })
            .transpose()
    }

    /// Fail on any parameter not taken.
    pub fn finish(self) -> Result<(), ApiError> {
        match self.0.first() {
            None => Ok(()),
            Some((k, _)) => Err(ApiError::BadRequest(format!(
                "unknown query parameter `{k}`"
            ))),
        }
    }
}
