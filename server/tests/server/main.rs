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

/// A fresh directory for one test's files, and a free port for its bellowsd.
fn scratch(tag: &str) -> (std::path::PathBuf, u16) {
    let dir = std::env::temp_dir().join(format!("bellows-{tag}-{}-{}", std::process::id(), bellows_server::store::now_us()));
    std::fs::create_dir_all(&dir).expect("dir");
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("port").local_addr().expect("addr").port();
    (dir, port)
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
