//! The per-client connection cap (`--max-connections-per-client`): one address that holds
//! its share of the connections is answered `429` at once on one more, while every other
//! address is still served; without it one client could hold all `--max-connections`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use crate::support::server::{Answer, Server, addr, detail, read_answer, temp_dir};

/// A connection to `url` from `source` (any address of 127.0.0.0/8 is this host's).
fn connect_from(source: &str, url: &str) -> TcpStream {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
        .unwrap();
    let to: SocketAddr = addr(url).parse().unwrap();
    let s = rt.block_on(async {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(format!("{source}:0").parse().unwrap()).unwrap();
        socket.connect(to).await.unwrap().into_std().unwrap()
    });
    s.set_nonblocking(false).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s
}

/// `GET path` from `source`, on a connection of its own.
fn get_from(source: &str, url: &str, path: &str) -> Answer {
    let mut s = connect_from(source, url);
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
        addr(url)
    )
    .unwrap();
    read_answer(&mut s)
}

/// A connection from `source` that sends half a request and waits.
fn stalled_from(source: &str, url: &str) -> TcpStream {
    let mut s = connect_from(source, url);
    write!(s, "GET /livez HTTP/1.1\r\nHost: {}\r\n", addr(url)).unwrap();
    s
}

/// `n` connections from 127.0.0.1 stalled in their headers, returned once the server counts
/// them (and the scrape that asks), so that the next connection meets them.
fn held_from_127_0_0_1(url: &str, n: u64) -> Vec<TcpStream> {
    let held: Vec<TcpStream> = (0..n).map(|_| stalled_from("127.0.0.1", url)).collect();
    let until = Instant::now() + Duration::from_secs(20);
    while metric(url, "riskcert_http_connections") < n + 1 {
        assert!(
            Instant::now() < until,
            "the {n} connections were never counted"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    held
}

/// The value of the metric line `name` (no labels) in a scrape from 127.0.0.2.
fn metric(url: &str, name: &str) -> u64 {
    let a = get_from("127.0.0.2", url, "/metrics");
    let text = String::from_utf8(a.body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .unwrap_or_else(|| panic!("no {name} in the scrape"))
        .parse()
        .unwrap()
}

/// With `--max-connections-per-client 3`, a fourth connection from 127.0.0.1, while three
/// stall in their headers, is answered `429` problem+json at once (not after
/// `--header-timeout`), naming the setting, with `Retry-After`; 127.0.0.2 is served
/// meanwhile; the refusal is counted; once one of the three closes, 127.0.0.1 is served.
#[test]
fn a_client_holding_its_share_is_refused_and_others_are_served() {
    let dir = temp_dir("per-client-cap");
    let srv = Server::start(
        &dir,
        &[
            "--max-connections",
            "8",
            "--max-connections-per-client",
            "3",
            "--header-timeout",
            "60s",
        ],
    );
    let mut held = held_from_127_0_0_1(&srv.url, 3);

    let t = Instant::now();
    let refused = get_from("127.0.0.1", &srv.url, "/livez");
    assert_eq!(
        refused.status,
        429,
        "{}",
        String::from_utf8_lossy(&refused.body)
    );
    assert!(
        t.elapsed() < Duration::from_secs(15),
        "answered after {:?}",
        t.elapsed()
    );
    assert_eq!(
        refused.header("content-type"),
        Some("application/problem+json")
    );
    assert!(refused.header("retry-after").is_some());
    assert_eq!(refused.header("x-content-type-options"), Some("nosniff"));
    let why = detail(&refused);
    assert!(
        why.contains("--max-connections-per-client") && why.contains('3'),
        "{why}"
    );

    assert_eq!(get_from("127.0.0.2", &srv.url, "/livez").status, 200);
    assert_eq!(
        metric(&srv.url, "riskcert_http_connections_refused_total"),
        1
    );

    drop(held.pop());
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let a = get_from("127.0.0.1", &srv.url, "/livez");
        if a.status == 200 {
            break;
        }
        assert_eq!(a.status, 429);
        assert!(
            Instant::now() < until,
            "a closed connection never freed its share"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The held connections were never answered: the cap did not touch them.
    let mut buf = [0u8; 16];
    held[0].set_nonblocking(true).unwrap();
    assert!(
        held[0].read(&mut buf).is_err(),
        "a held connection was answered or closed"
    );
}

/// Refusals hold no served slot: with `--max-connections 4` and two slots held by one
/// client's stalled connections, twenty more connections from that client, refused and
/// never read nor closed, leave another client served at once. Each refusal used to keep a
/// slot for two seconds, so the other client waited behind all twenty (about 20 s).
#[test]
fn refused_connections_take_no_served_slot() {
    let dir = temp_dir("per-client-flood");
    let srv = Server::start(
        &dir,
        &[
            "--max-connections",
            "4",
            "--max-connections-per-client",
            "2",
            "--header-timeout",
            "60s",
        ],
    );
    let _held = held_from_127_0_0_1(&srv.url, 2);
    let _flood: Vec<TcpStream> = (0..20)
        .map(|_| stalled_from("127.0.0.1", &srv.url))
        .collect();
    let t = Instant::now();
    assert_eq!(get_from("127.0.0.2", &srv.url, "/livez").status, 200);
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "another client waited {:?} behind refused connections",
        t.elapsed()
    );
}
