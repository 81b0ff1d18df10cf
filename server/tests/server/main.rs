//! The server crate's integration tests, one binary (linking is the costliest step here).

mod crash;
mod fds;
mod pipeline;
mod store;

use std::process::Child;
use std::time::Duration;

use bellows_client::Client;

/// A bellowsd process, killed when dropped.
struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A client of the bellowsd on `port`, once it serves a pose (at most 15 s).
async fn connect(port: u16) -> Client {
    for _ in 0..300 {
        if let Ok(mut c) = Client::connect(&format!("http://127.0.0.1:{port}")).await
            && c.get_pose("joint0").await.is_ok()
        {
            return c;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("bellowsd did not come up");
}
