//! Hostile clients, over a real socket: each test is named for a defect a hostile (or merely
//! careless) client found, and fails when it comes back.

mod support;

use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use support::TestServer;

/// Reads until the server closes the connection (EOF or reset); how long that took, or `None`
/// when it stayed open for `within`.
async fn closed_within(stream: &mut TcpStream, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    let mut buf = [0u8; 1024];
    loop {
        let left = within.checked_sub(start.elapsed())?;
        match tokio::time::timeout(left, stream.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            Ok(Ok(_)) => continue,
        }
    }
}

fn addr(s: &TestServer) -> String {
    s.base.trim_start_matches("http://").to_owned()
}

/// `/healthz` on a fresh connection (no pooling), timed.
async fn healthz(s: &TestServer) -> (u16, Duration) {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap();
    let start = Instant::now();
    let res = client.get(s.url("/healthz")).send().await.expect("healthz");
    (res.status().as_u16(), start.elapsed())
}

/// Connections that sent half a request line used to stay open for good: enough of them used
/// every descriptor and `/healthz` stopped answering. Now at most `--max-connections` are open,
/// `/healthz` still gets in, and each is closed within `--header-timeout-secs`.
#[tokio::test]
async fn half_request_lines_neither_exhaust_connections_nor_stop_healthz() {
    let s = TestServer::start_with(|c| {
        c.max_connections = 64;
        c.header_timeout_secs = 3;
    })
    .await;
    let mut slow = Vec::new();
    for _ in 0..300 {
        let mut stream = TcpStream::connect(addr(&s)).await.expect("connect");
        stream.write_all(b"GET /healthz HT").await.expect("write");
        slow.push(stream);
    }
    let (status, took) = healthz(&s).await;
    assert_eq!(status, 200);
    // Generous for a loaded 2-core machine; blocked, it never answered at all.
    assert!(took < Duration::from_secs(5), "/healthz took {took:?}");
    // Every slow connection is closed: the older ones at once (to make room), the newest 64
    // within the header timeout (3 s; 12 s allows for a loaded machine).
    let start = Instant::now();
    for (i, stream) in slow.iter_mut().enumerate() {
        let left = Duration::from_secs(12).saturating_sub(start.elapsed());
        assert!(
            closed_within(stream, left).await.is_some(),
            "slow connection {i} still open {:?} after the last was opened",
            start.elapsed()
        );
    }
    let (status, _) = healthz(&s).await;
    assert_eq!(status, 200);
}

/// A connection that never sends a byte, and a kept-alive one nobody uses, used to stay open
/// for good. Now the first is closed after the header timeout and the second after the
/// keep-alive timeout.
#[tokio::test]
async fn silent_and_idle_keep_alive_connections_are_closed() {
    let s = TestServer::start_with(|c| {
        c.header_timeout_secs = 2;
        c.keep_alive_secs = 3;
    })
    .await;
    let mut silent = TcpStream::connect(addr(&s)).await.unwrap();
    let mut kept = TcpStream::connect(addr(&s)).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    // The answer first (keep-alive: the connection stays open after it).
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), kept.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"), "{:?}", &buf[..n]);
    let silent_closed = closed_within(&mut silent, Duration::from_secs(15))
        .await
        .expect("the silent connection is closed");
    assert!(
        silent_closed >= Duration::from_millis(1500),
        "closed too early: {silent_closed:?}"
    );
    let kept_closed = closed_within(&mut kept, Duration::from_secs(15))
        .await
        .expect("the idle kept-alive connection is closed");
    // It stays usable for a while (keep-alive 3 s, less the time the silent one took).
    assert!(
        silent_closed + kept_closed >= Duration::from_millis(2500),
        "closed too early: {:?}",
        silent_closed + kept_closed
    );
}

/// A request in flight is not cut off by the timeouts (a body sent slower than both), and a
/// full set of idle connections does not keep a real request out.
#[tokio::test]
async fn busy_connections_are_not_cut_off() {
    let s = TestServer::start_with(|c| {
        c.header_timeout_secs = 1;
        c.keep_alive_secs = 1;
        c.max_connections = 4;
        c.admin_token = None;
        c.client_token = None;
    })
    .await;
    let mut stream = TcpStream::connect(addr(&s)).await.unwrap();
    let body = br#"{"name": "Slow Body"}"#;
    let head = format!(
        "POST /v1/projects HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(&body[..5]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    stream.write_all(&body[5..]).await.unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), stream.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(
        buf[..n].starts_with(b"HTTP/1.1 201"),
        "{}",
        String::from_utf8_lossy(&buf[..n])
    );
    // Four idle connections fill the limit; the next real request still gets in.
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(TcpStream::connect(addr(&s)).await.unwrap());
    }
    let (status, _) = healthz(&s).await;
    assert_eq!(status, 200);
}
