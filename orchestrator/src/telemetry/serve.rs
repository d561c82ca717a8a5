//! `/metrics` (and `/healthz`) over HTTP/1.1 for Prometheus, on hyper with a tokio runtime of
//! its own (one thread), so that a synchronous command can serve it too. Every connection is a
//! task of its own: an idle or slow client delays nobody. A request's head must arrive within
//! [`HEADER_READ_TIMEOUT`] and fit [`MAX_HEADER_BYTES`]; bodies are never read; a connection
//! that has asked nothing for [`IDLE_TIMEOUT`] is closed; past [`MAX_CONNECTIONS`] the oldest
//! idle connection is evicted (logged once).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::{TokioIo, TokioTimer};

use super::metrics::Metrics;

/// Open connections at most; the next one evicts the oldest idle connection.
pub const MAX_CONNECTIONS: usize = 1024;
/// A request's head (request line and headers) must fit this (hyper's smallest read buffer).
pub const MAX_HEADER_BYTES: usize = 8 * 1024;
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(5);
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(30);

#[derive(Debug, thiserror::Error)]
#[error("metrics endpoint on {addr}: {source}")]
pub struct ServeError {
    addr: String,
    source: std::io::Error,
}

/// Serves until dropped.
#[derive(Debug)]
pub struct MetricsServer {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MetricsServer {
    /// Binds `addr` (port 0: any free port; see [`addr`](Self::addr)).
    pub fn start(addr: SocketAddr, metrics: Arc<Metrics>) -> Result<Self, ServeError> {
        Self::start_with(addr, metrics, MAX_CONNECTIONS)
    }

    /// [`start`](Self::start) with another connection cap.
    pub fn start_with(addr: SocketAddr, metrics: Arc<Metrics>, max_connections: usize) -> Result<Self, ServeError> {
        let err = |source| ServeError { addr: addr.to_string(), source };
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(err)?;
        let std_listener = std::net::TcpListener::bind(addr).map_err(err)?;
        std_listener.set_nonblocking(true).map_err(err)?;
        let addr = std_listener.local_addr().map_err(err)?;
        let listener = {
            let _guard = runtime.enter();
            tokio::net::TcpListener::from_std(std_listener).map_err(err)?
        };
        let (stop, stopped) = tokio::sync::oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("metrics".into())
            .spawn(move || runtime.block_on(serve(listener, metrics, max_connections.max(1), stopped)))
            .map_err(err)?;
        Ok(Self { addr, stop: Some(stop), thread: Some(thread) })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// One open connection as the accept loop sees it.
#[derive(Debug)]
struct Connection {
    /// Milliseconds since the server started, at the last request's end (or the accept).
    last_active_ms: Arc<AtomicU64>,
    busy: Arc<AtomicBool>,
    abort: tokio::task::AbortHandle,
}

#[derive(Debug)]
struct Connections {
    open: BTreeMap<u64, Connection>,
    next: u64,
    cap: usize,
    cap_logged: bool,
}

impl Connections {
    /// Makes room for one more: evicts the idle connection that has been idle longest.
    fn make_room(&mut self) {
        if self.open.len() < self.cap {
            return;
        }
        if !self.cap_logged {
            self.cap_logged = true;
            tracing::warn!("metrics endpoint: {} connections open; evicting the oldest idle ones", self.cap);
        }
        let oldest = self
            .open
            .iter()
            .filter(|(_, c)| !c.busy.load(Ordering::Relaxed))
            .min_by_key(|(_, c)| c.last_active_ms.load(Ordering::Relaxed))
            .map(|(id, _)| *id);
        if let Some(id) = oldest.and_then(|id| self.open.remove(&id)) {
            id.abort.abort();
        }
    }
}

async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    cap: usize,
    mut stopped: tokio::sync::oneshot::Receiver<()>,
) {
    let started = Instant::now();
    let connections = Arc::new(Mutex::new(Connections { open: BTreeMap::new(), next: 0, cap, cap_logged: false }));
    loop {
        let accepted = tokio::select! {
            _ = &mut stopped => break,
            accepted = listener.accept() => accepted,
        };
        let Ok((stream, _)) = accepted else { continue };
        let Ok(mut open) = connections.lock() else { break };
        open.make_room();
        let id = open.next;
        open.next += 1;
        let now_ms = || started.elapsed().as_millis() as u64;
        let (last_active_ms, busy) = (Arc::new(AtomicU64::new(now_ms())), Arc::new(AtomicBool::new(false)));
        let task = tokio::spawn(connection(
            stream,
            metrics.clone(),
            started,
            last_active_ms.clone(),
            busy.clone(),
            connections.clone(),
            id,
        ));
        open.open.insert(id, Connection { last_active_ms, busy, abort: task.abort_handle() });
    }
}

/// Serves one connection until the client closes it, it idles past [`IDLE_TIMEOUT`], or it is
/// evicted.
async fn connection(
    stream: tokio::net::TcpStream,
    metrics: Arc<Metrics>,
    started: Instant,
    last_active_ms: Arc<AtomicU64>,
    busy: Arc<AtomicBool>,
    connections: Arc<Mutex<Connections>>,
    id: u64,
) {
    let service = {
        let (last_active_ms, busy) = (last_active_ms.clone(), busy.clone());
        hyper::service::service_fn(move |request: Request<Incoming>| {
            busy.store(true, Ordering::Relaxed);
            let response = answer(&request, &metrics);
            last_active_ms.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
            busy.store(false, Ordering::Relaxed);
            async move { Ok::<_, std::convert::Infallible>(response) }
        })
    };
    let served = hyper::server::conn::http1::Builder::new()
        .timer(TokioTimer::new())
        .header_read_timeout(HEADER_READ_TIMEOUT)
        .max_buf_size(MAX_HEADER_BYTES)
        .serve_connection(TokioIo::new(stream), service);
    let idle_watch = async {
        loop {
            tokio::time::sleep(IDLE_TIMEOUT / 4).await;
            let idle_ms = (started.elapsed().as_millis() as u64).saturating_sub(last_active_ms.load(Ordering::Relaxed));
            if !busy.load(Ordering::Relaxed) && Duration::from_millis(idle_ms) >= IDLE_TIMEOUT {
                break;
            }
        }
    };
    tokio::select! {
        _ = served => {}
        () = idle_watch => {}
    }
    if let Ok(mut open) = connections.lock() {
        open.open.remove(&id);
    }
}

fn answer(request: &Request<Incoming>, metrics: &Metrics) -> Response<Full<Bytes>> {
    let text = |status: StatusCode, body: &str| {
        let mut response = Response::new(Full::new(Bytes::from(body.to_string())));
        *response.status_mut() = status;
        response
    };
    match (request.method(), request.uri().path()) {
        (&Method::GET, "/metrics") => {
            let mut response = Response::new(Full::new(Bytes::from(metrics.encode())));
            if let Ok(value) = "text/plain; version=0.0.4; charset=utf-8".parse() {
                response.headers_mut().insert(hyper::header::CONTENT_TYPE, value);
            }
            response
        }
        (&Method::GET, "/healthz") => text(StatusCode::OK, "ok\n"),
        (&Method::GET, _) => text(StatusCode::NOT_FOUND, "only /metrics and /healthz are served here\n"),
        _ => text(StatusCode::METHOD_NOT_ALLOWED, "GET /metrics\n"),
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Read as _, Write as _};
    use std::net::TcpStream;

    use super::*;

    /// A GET, failing where the answer takes longer than a Prometheus scrape may.
    fn get(addr: SocketAddr, path: &str) -> String {
        let mut stream = TcpStream::connect(addr).expect("connect");
        stream.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
        write!(stream, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").expect("write");
        let mut out = String::new();
        stream.read_to_string(&mut out).expect("read");
        out
    }

    #[test]
    fn serves_the_registry_health_and_nothing_else() {
        let metrics = Arc::new(Metrics::new().expect("metrics"));
        metrics.learner.transitions_received.inc_by(3);
        metrics.station.decisions.with_label_values(&["st-a", "human"]).inc();
        let server = MetricsServer::start("127.0.0.1:0".parse().expect("addr"), metrics).expect("server");
        let page = get(server.addr(), "/metrics");
        assert!(page.starts_with("HTTP/1.1 200 OK"), "{page}");
        assert!(page.contains("blendlab_transitions_received_total 3"), "{page}");
        assert!(page.contains("blendlab_decisions_total{controller=\"human\",station=\"st-a\"} 1"), "{page}");
        assert!(get(server.addr(), "/healthz").starts_with("HTTP/1.1 200"));
        assert!(get(server.addr(), "/").starts_with("HTTP/1.1 404"));
    }

    #[test]
    fn idle_connections_and_oversized_heads_delay_no_scrape() {
        let metrics = Arc::new(Metrics::new().expect("metrics"));
        let server = MetricsServer::start("127.0.0.1:0".parse().expect("addr"), metrics).expect("server");
        let idle: Vec<TcpStream> = (0..50).map(|_| TcpStream::connect(server.addr()).expect("idle")).collect();
        let mut huge = TcpStream::connect(server.addr()).expect("connect");
        let _ = write!(huge, "GET /metrics HTTP/1.1\r\nX-Big: {}\r\n\r\n", "a".repeat(64 * 1024));
        let mut refused = String::new();
        let _ = huge.read_to_string(&mut refused);
        assert!(!refused.starts_with("HTTP/1.1 200"), "an oversized head is not served: {refused:.80}");
        // The old one-connection-at-a-time server waited 2 s per idle socket here.
        assert!(get(server.addr(), "/metrics").starts_with("HTTP/1.1 200"));
        drop(idle);
    }

    #[test]
    fn past_the_cap_the_oldest_idle_connection_is_evicted() {
        let metrics = Arc::new(Metrics::new().expect("metrics"));
        let server = MetricsServer::start_with("127.0.0.1:0".parse().expect("addr"), metrics, 8).expect("server");
        let mut first = TcpStream::connect(server.addr()).expect("first");
        first.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
        std::thread::sleep(Duration::from_millis(50));
        let _others: Vec<TcpStream> = (0..8).map(|_| TcpStream::connect(server.addr()).expect("idle")).collect();
        std::thread::sleep(Duration::from_millis(100));
        // Evicted: the server closed it (end of stream, well before the head timeout).
        let mut byte = [0u8; 1];
        assert_eq!(first.read(&mut byte).expect("closed, not timed out"), 0);
        assert!(get(server.addr(), "/metrics").starts_with("HTTP/1.1 200"), "a scrape still gets in");
    }
}
