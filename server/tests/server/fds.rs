//! bellowsd out of file descriptors: accepting pauses and resumes, the
//! server goes on serving, and the log says so once rather than per retry.

use std::process::{Command, Stdio};
use std::time::Duration;

use crate::{Killed, connect, listen_anywhere, ready_port, scratch};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn running_out_of_descriptors_pauses_accepting_and_serving_goes_on() {
    let dir = scratch("fds");
    let log = dir.join("bellowsd.log");
    // 96 descriptors: room to start (about 25 are open once serving), not for 150 clients.
    let server = Killed(
        Command::new("sh")
            .args(["-c", "ulimit -n 96 && exec \"$0\" \"$@\""])
            .arg(env!("CARGO_BIN_EXE_bellowsd"))
            .args(listen_anywhere(&dir))
            .arg("--db")
            .arg(dir.join("bellows.db"))
            .env("RUST_LOG", "bellows_server::net=info,warn")
            .env("NO_COLOR", "1")
            .stdout(std::fs::File::create(&log).expect("log"))
            .stderr(Stdio::null())
            .spawn()
            .expect("bellowsd starts"),
    );
    let port = ready_port(&dir).await;
    let mut c = connect(port).await;
    // The kernel completes these handshakes into the listen backlog; bellowsd
    // runs out of descriptors accepting them.
    let flood: Vec<_> = (0..150).map(|_| std::net::TcpStream::connect(("127.0.0.1", port)).expect("connect")).collect();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    // The connection it already had goes on working meanwhile.
    assert!(c.get_pose("joint0").await.is_ok(), "an accepted client is served while accepting fails");
    drop(flood);
    // Once they are gone, a new client is accepted and served.
    let mut fresh = connect(port).await;
    assert!(fresh.list_joints().await.is_ok());
    drop(server);
    let text = std::fs::read_to_string(&log).expect("log");
    // Once per episode of failing, not per retry (every 50 ms over a second
    // would be about 20): the backlog draining after the flood may make one more.
    let episodes = text.matches("could not accept a connection").count();
    assert!((1..=3).contains(&episodes), "warned {episodes} times, not once per episode:\n{text}");
    assert_eq!(text.matches("accepting connections again").count(), episodes, "{text}");
    assert!(text.contains("Too many open files"), "{text}");
    assert!(text.contains("accepting connections again"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}
