//! Failure injection for the end-to-end tests (`crates/cli/tests`), read here in the binary so
//! that no library reads the environment.
//!
//! `SHELLMARCH_TEST_FAIL_RANK=R`: rank `R` fails when compositing starts (its first
//! `all_reduce_max_u32`, the compositor's first collective), i.e. after loading and rendering its
//! clusters, while the other ranks wait in that collective: it stops every rank the way an
//! error on one rank does ([`Comm::abort`] with the rank and the message).

use shellmarch_composite::Comm;

/// Environment variable naming the rank that fails mid-render (tests only).
pub const FAIL_RANK_ENV: &str = "SHELLMARCH_TEST_FAIL_RANK";

/// `comm`, or `comm` wrapped so that the rank in [`FAIL_RANK_ENV`] fails mid-render.
pub fn wrap(comm: Box<dyn Comm>) -> Box<dyn Comm> {
    match std::env::var(FAIL_RANK_ENV)
        .ok()
        .and_then(|v| v.trim().parse().ok())
    {
        Some(rank) => Box::new(FailingRank { inner: comm, rank }),
        None => comm,
    }
}

struct FailingRank {
    inner: Box<dyn Comm>,
    rank: usize,
}

impl Comm for FailingRank {
    fn rank(&self) -> usize {
        self.inner.rank()
    }
    fn size(&self) -> usize {
        self.inner.size()
    }
    fn all_reduce_max_u32(&self, v: u32) -> u32 {
        if self.inner.rank() == self.rank {
            let msg = format!(
                "rank {}: error: injected failure ({FAIL_RANK_ENV}) when compositing starts",
                self.rank
            );
            eprintln!("{msg}");
            self.inner.abort(&msg);
        }
        self.inner.all_reduce_max_u32(v)
    }
    fn all_to_all_v(
        &self,
        send: &[u8],
        send_counts: &[usize],
        recv: &mut [u8],
        recv_counts: &[usize],
    ) {
        self.inner
            .all_to_all_v(send, send_counts, recv, recv_counts)
    }
    fn gather_v(&self, send: &[u8], recv: Option<(&mut [u8], &[usize])>) {
        self.inner.gather_v(send, recv)
    }
    fn abort(&self, msg: &str) -> ! {
        self.inner.abort(msg)
    }
    fn max_message_bytes(&self) -> usize {
        self.inner.max_message_bytes()
    }
}
