//! Retries of calls that fail transiently (a busy database, a dropped connection), with
//! exponential backoff while the job's lease is still held.

use std::time::{Duration, Instant};

use super::incumbent;
use crate::store;

/// First wait after a transient write error, and the longest.
const RETRY_FIRST: Duration = Duration::from_millis(50);
const RETRY_MAX: Duration = Duration::from_secs(2);

/// Errors that may go away when the call is repeated.
pub trait Transient {
    /// Whether to retry.
    fn is_transient(&self) -> bool;
}

impl Transient for store::StoreError {
    fn is_transient(&self) -> bool {
        store::StoreError::is_transient(self)
    }
}

impl Transient for incumbent::IncumbentError {
    fn is_transient(&self) -> bool {
        matches!(self, incumbent::IncumbentError::Store(e) if e.is_transient())
    }
}

/// The retry loop of `with_retry`, with `on_retry` called before each wait.
pub async fn retry_transient<T, E: Transient, F, Fut>(
    held_until: Instant,
    mut op: F,
    mut on_retry: impl FnMut(&E),
) -> Result<T, E>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, E>>,
{
    let mut wait = RETRY_FIRST;
    loop {
        match op().await {
            Err(e) if e.is_transient() && Instant::now() + wait < held_until => {
                on_retry(&e);
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(RETRY_MAX);
            }
            r => return r,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Transient, retry_transient};
    use std::time::{Duration, Instant};

    #[derive(Debug)]
    struct Busy(bool);
    impl Transient for Busy {
        fn is_transient(&self) -> bool {
            self.0
        }
    }

    /// Transient errors are retried (with a callback each time) until the call succeeds;
    /// a permanent error, or a lease about to end, stops the retries at once.
    #[test]
    fn transient_errors_are_retried_while_the_lease_is_held() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let held = Instant::now() + Duration::from_secs(30);
            let mut calls = 0;
            let mut retries = 0;
            let r: Result<u8, Busy> = retry_transient(
                held,
                || {
                    calls += 1;
                    let n = calls;
                    async move { if n < 3 { Err(Busy(true)) } else { Ok(7) } }
                },
                |_| retries += 1,
            )
            .await;
            assert_eq!((r.unwrap(), calls, retries), (7, 3, 2));

            let mut calls = 0;
            let r: Result<u8, Busy> = retry_transient(
                held,
                || {
                    calls += 1;
                    async { Err(Busy(false)) }
                },
                |_| {},
            )
            .await;
            assert!(r.is_err());
            assert_eq!(calls, 1, "a permanent error is not retried");

            let mut calls = 0;
            let r: Result<u8, Busy> = retry_transient(
                Instant::now(),
                || {
                    calls += 1;
                    async { Err(Busy(true)) }
                },
                |_| {},
            )
            .await;
            assert!(r.is_err());
            assert_eq!(calls, 1, "no retry past the lease");
        });
    }
}
