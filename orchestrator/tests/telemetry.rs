//! A real Prometheus server (Debian's, installed by `scripts/setup.sh`) on 127.0.0.1 scrapes a
//! running learner and station; `promtool check metrics` passes on both endpoints and PromQL
//! over the scraped data returns the series the dashboards use.

use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use blendlab_orchestrator::net;

mod common;
use common::{Reaped, blendlab};

/// `None` until something answers on `addr`.
fn http_get(addr: &str, path: &str) -> Option<(u16, String)> {
    let mut stream = TcpStream::connect(addr).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(stream, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").ok()?;
    let mut raw = String::new();
    stream.read_to_string(&mut raw).ok()?;
    let status = raw.split_whitespace().nth(1)?.parse().ok()?;
    let body = raw.split_once("\r\n\r\n").map(|(_, b)| b.to_string())?;
    Some((status, body))
}

fn wait_for(what: &str, limit: Duration, mut ready: impl FnMut() -> bool) {
    let started = Instant::now();
    while !ready() {
        assert!(started.elapsed() < limit, "{what}: nothing after {limit:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn url_encode(query: &str) -> String {
    query
        .bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'_' | b'.' | b'-' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

fn tool(name: &str) -> String {
    let path = format!("/usr/bin/{name}");
    assert!(
        std::path::Path::new(&path).exists(),
        "{path} is missing: scripts/setup.sh installs Debian's `prometheus` package, which has it"
    );
    path
}

fn promtool_check_metrics(text: &str) -> std::process::Output {
    let mut child = Command::new(tool("promtool"))
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool");
    child.stdin.take().expect("stdin").write_all(text.as_bytes()).expect("write");
    child.wait_with_output().expect("promtool output")
}

/// The PromQL result vector of `query` (empty until Prometheus has scraped something).
fn promql(prometheus: &str, query: &str) -> Vec<serde_json::Value> {
    let Some((200, body)) = http_get(prometheus, &format!("/api/v1/query?query={}", url_encode(query))) else {
        return Vec::new();
    };
    let value: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
    value["data"]["result"].as_array().cloned().unwrap_or_default()
}

#[test]
fn prometheus_scrapes_a_running_station_and_learner() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Real time at 50 steps/s: 8 decisions of 50 steps and a short evaluation, about 10 s.
    let study = "[study]\nid = \"scraped\"\n[protocol]\ntraining_trials = 1\ndecisions_per_trial = 8\n\
                 offline_gradient_steps = 5\nevaluation_trials = 1\nevaluation_trial_steps = 100\nsteps_per_s = 50.0\n\
                 [station]\npace = \"real_time\"\n[learner]\nhidden = [16]\nbatch_size = 4\n\
                 learning_starts_transitions = 2\n[[subjects]]\nid = \"p00\"\nprofile = \"expressive\"\n";
    let file = dir.path().join("study.toml");
    std::fs::write(&file, study).expect("write");
    let file = file.to_str().expect("utf8");
    let port = || net::free_local_port().expect("port");
    let endpoint = net::tcp_endpoint(port());
    let (learner_addr, station_addr, prometheus_addr) =
        (format!("127.0.0.1:{}", port()), format!("127.0.0.1:{}", port()), format!("127.0.0.1:{}", port()));

    let _router = blendlab(&["router", "--listen", &endpoint], false);
    let _learner = blendlab(&["learner", "--study", file, "--connect", &endpoint, "--metrics", &learner_addr], false);
    let mut station =
        blendlab(&["station", "--study", file, "--connect", &endpoint, "--metrics", &station_addr], false);

    // The shipped scrape configuration, pointed at this test's ports.
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../dashboards/prometheus/blendlab.yml"))
            .expect("dashboards/prometheus/blendlab.yml");
    let config = shipped
        .replace("127.0.0.1:9464", &learner_addr)
        .replace("127.0.0.1:9465", &station_addr)
        .replace("scrape_interval: 5s", "scrape_interval: 1s");
    assert_ne!(config, shipped, "the shipped file names the default ports");
    let config_path = dir.path().join("prometheus.yml");
    std::fs::write(&config_path, &config).expect("config");
    let check = Command::new(tool("promtool")).args(["check", "config"]).arg(&config_path).output().expect("promtool");
    assert!(check.status.success(), "promtool check config: {}", String::from_utf8_lossy(&check.stdout));

    wait_for("the station's first steps", Duration::from_secs(30), || {
        http_get(&station_addr, "/metrics").is_some_and(|(_, body)| body.contains("blendlab_env_steps_total{"))
    });
    wait_for("the learner's first transition", Duration::from_secs(30), || {
        http_get(&learner_addr, "/metrics")
            .is_some_and(|(_, body)| body.contains("blendlab_transitions_accepted_total{"))
    });
    for (name, addr) in [("learner", &learner_addr), ("station", &station_addr)] {
        let (status, text) = http_get(addr, "/metrics").expect("metrics");
        assert_eq!(status, 200);
        let out = promtool_check_metrics(&text);
        assert!(
            out.status.success() && out.stdout.is_empty(),
            "promtool check metrics on the {name}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }

    let data = dir.path().join("tsdb");
    let _prometheus = Reaped(
        Command::new(tool("prometheus"))
            .arg(format!("--config.file={}", config_path.display()))
            .arg(format!("--storage.tsdb.path={}", data.display()))
            .arg(format!("--web.listen-address={prometheus_addr}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("prometheus"),
    );
    wait_for("Prometheus scraping the learner", Duration::from_secs(60), || {
        !promql(&prometheus_addr, "blendlab_transitions_received_total > 0").is_empty()
    });
    wait_for("Prometheus scraping the station", Duration::from_secs(60), || {
        !promql(&prometheus_addr, "sum by (controller) (blendlab_decisions_total)").is_empty()
    });
    let up = promql(&prometheus_addr, "up{job=~\"blendlab-.*\"} == 1");
    assert_eq!(up.len(), 2, "both targets up: {up:?}");
    let steps = promql(&prometheus_addr, "blendlab_env_steps_total{station=\"st-p00\"}");
    assert_eq!(steps.len(), 1, "{steps:?}");
    let accepted = promql(&prometheus_addr, "blendlab_transitions_accepted_total{agent=\"p00\"}");
    assert_eq!(accepted.len(), 1, "{accepted:?}");

    let finished = Instant::now();
    while station.0.try_wait().expect("wait").is_none() {
        assert!(finished.elapsed() < Duration::from_secs(120), "the station did not finish");
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(station.0.wait().expect("status").success());
}

/// Idle sockets that stay idle: each replaced before the endpoint's head timeout closes it, so
/// that `count` are open at every moment until `stop`.
fn hold_idle_connections(addr: String, count: usize, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) {
    let mut held: Vec<(TcpStream, Instant)> = Vec::new();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        held.retain(|(_, opened)| opened.elapsed() < Duration::from_secs(3));
        while held.len() < count {
            match TcpStream::connect(&addr) {
                Ok(s) => held.push((s, Instant::now())),
                Err(_) => break,
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A stream of what a hostile or broken client sends: oversized heads, garbage, and heads that
/// never finish.
fn send_garbage(addr: String, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> u64 {
    let requests: [Vec<u8>; 4] = [
        format!("GET /metrics HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n", "a".repeat(64 * 1024)).into_bytes(),
        b"NOT HTTP AT ALL\r\n\r\n".to_vec(),
        b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: ".to_vec(),
        b"POST /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n\r\nxxxx".to_vec(),
    ];
    let mut sent = 0u64;
    let mut slow = Vec::new();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        for request in &requests {
            if let Ok(mut s) = TcpStream::connect(&addr) {
                let _ = s.write_all(request);
                sent += 1;
                slow.push(s);
            }
        }
        slow.truncate(64);
        std::thread::sleep(Duration::from_millis(50));
    }
    sent
}

#[test]
fn every_scrape_succeeds_within_a_second_through_idle_connections_and_garbage() {
    let dir = tempfile::tempdir().expect("tempdir");
    let study = "[study]\nid = \"besieged\"\n[[subjects]]\nid = \"p00\"\nprofile = \"expressive\"\n";
    let file = dir.path().join("study.toml");
    std::fs::write(&file, study).expect("write");
    let file = file.to_str().expect("utf8");
    let port = || net::free_local_port().expect("port");
    let endpoint = net::tcp_endpoint(port());
    let (metrics_addr, prometheus_addr) = (format!("127.0.0.1:{}", port()), format!("127.0.0.1:{}", port()));
    let _router = blendlab(&["router", "--listen", &endpoint], false);
    // A learner with no station: it serves its metrics and waits.
    let _learner = blendlab(&["learner", "--study", file, "--connect", &endpoint, "--metrics", &metrics_addr], false);
    wait_for("the learner's /metrics", Duration::from_secs(30), || {
        http_get(&metrics_addr, "/metrics").is_some_and(|(status, _)| status == 200)
    });

    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let holder = {
        let (addr, stop) = (metrics_addr.clone(), stop.clone());
        std::thread::spawn(move || hold_idle_connections(addr, 200, stop))
    };
    let garbage = {
        let (addr, stop) = (metrics_addr.clone(), stop.clone());
        std::thread::spawn(move || send_garbage(addr, stop))
    };
    // Scrapes every second that fail past one second.
    let config = format!(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\nscrape_configs:\n  - job_name: besieged\n    \
         static_configs:\n      - targets: ['{metrics_addr}']\n"
    );
    let config_path = dir.path().join("prometheus.yml");
    std::fs::write(&config_path, &config).expect("config");
    let _prometheus = Reaped(
        Command::new(tool("prometheus"))
            .arg(format!("--config.file={}", config_path.display()))
            .arg(format!("--storage.tsdb.path={}", dir.path().join("tsdb").display()))
            .arg(format!("--web.listen-address={prometheus_addr}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("prometheus"),
    );
    wait_for("Prometheus's first scrape", Duration::from_secs(60), || {
        !promql(&prometheus_addr, "up{job=\"besieged\"}").is_empty()
    });
    std::thread::sleep(Duration::from_secs(20));
    let number = |query: &str| -> f64 {
        let result = promql(&prometheus_addr, query);
        result.first().and_then(|r| r["value"][1].as_str()).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN)
    };
    let scrapes = number("count_over_time(up{job=\"besieged\"}[20s])");
    let worst_up = number("min_over_time(up{job=\"besieged\"}[20s])");
    let slowest_s = number("max_over_time(scrape_duration_seconds{job=\"besieged\"}[20s])");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = holder.join();
    let sent = garbage.join().expect("garbage thread");
    assert!(sent > 100, "the endpoint was sent garbage ({sent} requests)");
    assert!(scrapes >= 15.0, "Prometheus scraped {scrapes} times in 20 s at 1 s intervals");
    assert_eq!(worst_up, 1.0, "a scrape failed or passed its 1 s timeout");
    assert!(slowest_s < 1.0, "the slowest scrape took {slowest_s} s");
    assert!(http_get(&metrics_addr, "/healthz").is_some_and(|(status, body)| status == 200 && body == "ok\n"));
}
