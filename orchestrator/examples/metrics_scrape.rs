//! How long a `/metrics` scrape takes while idle connections sit on the endpoint (the way a port
//! scanner, a health check or a half-open socket on a lab network would): for 0, 50 and 200
//! idle connections, five scrapes each, their latencies in milliseconds as JSON.
//!
//!     cargo run -p blendlab-orchestrator --example metrics_scrape

use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::{Duration, Instant};

use blendlab_orchestrator::telemetry::{Metrics, MetricsServer};

/// One scrape's latency, or `None` when it failed or took over 15 s.
fn scrape(addr: SocketAddr) -> Option<f64> {
    let started = Instant::now();
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(15)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(15))).ok()?;
    write!(stream, "GET /metrics HTTP/1.1\r\nHost: bench\r\nConnection: close\r\n\r\n").ok()?;
    let mut page = String::new();
    stream.read_to_string(&mut page).ok()?;
    page.starts_with("HTTP/1.1 200").then(|| started.elapsed().as_secs_f64() * 1e3)
}

fn main() {
    let metrics = Arc::new(Metrics::new().expect("metrics"));
    let server = MetricsServer::start("127.0.0.1:0".parse().expect("addr"), metrics).expect("server");
    let mut rows = Vec::new();
    for idle in [0usize, 50, 200] {
        let held: Vec<TcpStream> = (0..idle).filter_map(|_| TcpStream::connect(server.addr()).ok()).collect();
        std::thread::sleep(Duration::from_millis(200));
        let latencies: Vec<Option<f64>> = (0..5).map(|_| scrape(server.addr())).collect();
        rows.push(serde_json::json!({ "idle_connections": held.len(), "scrape_ms": latencies }));
        drop(held);
        std::thread::sleep(Duration::from_millis(200));
    }
    println!("{}", serde_json::to_string_pretty(&rows).expect("json"));
}
