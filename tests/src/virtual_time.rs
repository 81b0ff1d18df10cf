//! A server's time in a test's hands.
//!
//! The server, its simulated joint and its run writer run on one
//! [`MockClock`]; the test moves it in small steps. Before each step it
//! waits until every task and thread the last step woke has run, and the
//! mock device and the link have read every byte the other sent
//! ([`MockClock::settled`]), so that no timeout on the clock (the link's
//! request timeout, its silence watchdog, a session's deadman) fires
//! because the machine ran a task late. A busy machine makes such a test
//! slower, never wrong.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use bellows_device::clock::{MockClock, SharedClock};

/// The default step: shorter than any period the joint keeps (a set takes
/// about 1.7 ms), so that the mock device and the link see time go by as
/// they would on a real one.
pub const STEP: Duration = Duration::from_millis(1);

/// A mock clock and the steps that move it.
#[derive(Debug, Clone, Default)]
pub struct VirtualTime {
    /// The clock itself.
    pub clock: MockClock,
}

impl VirtualTime {
    /// A clock at zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// The clock, for [`bellows_server::config::Config::clock`].
    pub fn shared(&self) -> SharedClock {
        Arc::new(self.clock.clone())
    }

    /// Clock time since the start.
    pub fn elapsed(&self) -> Duration {
        self.clock.elapsed()
    }

    /// Moves the clock on by `d`, a [`STEP`] at a time.
    pub async fn run_for(&self, d: Duration) {
        self.clock.run_for(d, STEP).await;
    }

    /// Moves the clock a [`STEP`] at a time until `done` answers `Some`,
    /// asking it every `every` of clock time; panics once `limit` of clock
    /// time has gone by without it.
    pub async fn until<T, F, Fut>(&self, limit: Duration, every: Duration, what: &str, mut done: F) -> T
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = Option<T>>,
    {
        let end = self.elapsed() + limit;
        loop {
            self.clock.settle().await;
            if let Some(v) = done().await {
                return v;
            }
            assert!(self.elapsed() < end, "{what}: not within {limit:?} of clock time");
            self.run_for(every).await;
        }
    }

    /// Runs `fut` to its end, moving the clock a [`STEP`] at a time while
    /// it waits; panics once `limit` of clock time has gone by.
    pub async fn while_running<T>(&self, limit: Duration, fut: impl Future<Output = T>) -> T {
        tokio::pin!(fut);
        let end = self.elapsed() + limit;
        loop {
            tokio::select! {
                biased;
                v = &mut fut => return v,
                () = async {
                    self.clock.settle().await;
                    assert!(self.elapsed() < end, "not done within {limit:?} of clock time");
                    self.clock.advance(STEP);
                } => {}
            }
        }
    }

    /// A server on `config` (its clock replaced by this one) whose joint has
    /// made a valid pose, and a client of it.
    pub async fn serving(&self, mut config: bellows_server::config::Config) -> (crate::TestServer, bellows_client::Client) {
        config.clock = self.shared();
        let server = crate::spawn_server(config).await;
        let c = crate::client(&server.url()).await;
        let joint = c.clone().list_joints().await.expect("the joints").into_iter().next().expect("a joint").name;
        self.until(Duration::from_secs(10), Duration::from_millis(20), "a first pose", || {
            let (mut c, joint) = (c.clone(), joint.clone());
            async move { c.get_pose(&joint).await.ok().filter(|p| p.quality.valid) }
        })
        .await;
        (server, c)
    }
}
