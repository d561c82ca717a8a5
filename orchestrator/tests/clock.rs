//! Clock alignment: on loopback, and between two network namespaces joined by a veth pair that
//! this test makes (root only; skipped with a message elsewhere). Both share the kernel's
//! clock, so the true offset is zero and the estimate's error is what it reports.

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use blendlab_orchestrator::clock::{ClockOffset, measure, serve};
use blendlab_orchestrator::net;
use zenoh::Wait as _;

#[test]
fn loopback_offset_is_within_half_the_round_trip() {
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let router =
        zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("config")).wait().expect("router");
    let client = || {
        zenoh::open(net::client_config(std::slice::from_ref(&endpoint), Duration::from_secs(5)).expect("cfg"))
            .wait()
            .expect("client")
    };
    let (reference, station) = (client(), client());
    let _clock = serve(&reference, "clocked").expect("serve");
    let mut estimate = None;
    for _ in 0..20 {
        estimate = measure(&station, "clocked", 32, Duration::from_millis(500));
        if estimate.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let e = estimate.expect("the clock answered");
    eprintln!(
        "loopback: offset {:+.1} us, round trip {:.1} us, {} exchanges",
        e.offset_s * 1e6,
        e.round_trip_s * 1e6,
        e.exchanges
    );
    assert!(e.exchanges >= 16);
    assert!(e.offset_s.abs() <= e.round_trip_s / 2.0 + 1e-5, "{e:?}");
    assert!(e.round_trip_s < 0.05, "{e:?}");
    for s in [station, reference, router] {
        let _ = s.close().wait();
    }
}

/// Network namespaces and the processes in them, removed however the test ends.
struct Namespaces {
    names: Vec<String>,
    children: Vec<Child>,
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
        for name in &self.names {
            let _ = Command::new("ip").args(["netns", "del", name]).status();
        }
    }
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip").args(args).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

#[test]
fn offset_between_two_network_namespaces() {
    let tag = std::process::id() % 100_000;
    let (a, b) = (format!("bl-a-{tag}"), format!("bl-b-{tag}"));
    let mut ns = Namespaces { names: Vec::new(), children: Vec::new() };
    if !ip(&["netns", "add", &a]) {
        eprintln!("SKIPPED offset_between_two_network_namespaces: `ip netns add` failed (needs root and the ip tool)");
        return;
    }
    ns.names.push(a.clone());
    assert!(ip(&["netns", "add", &b]));
    ns.names.push(b.clone());
    let (va, vb) = (format!("va{tag}"), format!("vb{tag}"));
    let subnet = 1 + tag % 250;
    let (addr_a, addr_b) = (format!("10.199.{subnet}.1"), format!("10.199.{subnet}.2"));
    for args in [
        vec![
            "link",
            "add",
            va.as_str(),
            "netns",
            a.as_str(),
            "type",
            "veth",
            "peer",
            "name",
            vb.as_str(),
            "netns",
            b.as_str(),
        ],
        vec!["-n", a.as_str(), "addr", "add", &format!("{addr_a}/24"), "dev", va.as_str()],
        vec!["-n", b.as_str(), "addr", "add", &format!("{addr_b}/24"), "dev", vb.as_str()],
        vec!["-n", a.as_str(), "link", "set", va.as_str(), "up"],
        vec!["-n", b.as_str(), "link", "set", vb.as_str(), "up"],
        vec!["-n", a.as_str(), "link", "set", "lo", "up"],
        vec!["-n", b.as_str(), "link", "set", "lo", "up"],
    ] {
        assert!(ip(&args), "ip {args:?}");
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let study = dir.path().join("study.toml");
    std::fs::write(&study, "[study]\nid = \"netns\"\n[[subjects]]\nid = \"p\"\nprofile = \"stoic\"\n").expect("study");
    let endpoint = format!("tcp/{addr_a}:7447");
    let exe = env!("CARGO_BIN_EXE_blendlab");
    let spawn_in = |name: &str, args: &[&str]| {
        Command::new("ip").args(["netns", "exec", name, exe]).args(args).stdout(Stdio::null()).spawn().expect("spawn")
    };
    ns.children.push(spawn_in(&a, &["router", "--listen", &endpoint]));
    std::thread::sleep(Duration::from_millis(500));
    ns.children.push(spawn_in(&a, &["learner", "--study", study.to_str().expect("utf8"), "--connect", &endpoint]));
    let out = Command::new("ip")
        .args([
            "netns",
            "exec",
            &b,
            exe,
            "clock",
            "--study-id",
            "netns",
            "--connect",
            &endpoint,
            "--exchanges",
            "32",
            "--json",
        ])
        .output()
        .expect("clock");
    assert!(out.status.success(), "blendlab clock: {}", String::from_utf8_lossy(&out.stderr));
    let e: ClockOffset = serde_json::from_slice(&out.stdout).expect("json");
    eprintln!(
        "two namespaces over veth: offset {:+.1} us, round trip {:.1} us, {} exchanges",
        e.offset_s * 1e6,
        e.round_trip_s * 1e6,
        e.exchanges
    );
    assert!(e.offset_s.abs() <= e.round_trip_s / 2.0 + 1e-5, "{e:?}");
}
