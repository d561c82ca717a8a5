//! The workspace's layering, checked: the synchronous core never links the network, and no
//! crate's modules import each other in a circle.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use blendlab_tests::modgraph::ModGraph;
use blendlab_tests::repo_root;

/// Packages the sync core must never depend on, directly or through anything it uses.
const NETWORK_AND_SHELL: [&str; 5] = ["zenoh", "tokio", "rerun", "prometheus", "minifb"];
const SYNC_CORE: [&str; 4] = ["blendlab-core", "blendlab-env", "blendlab-agents", "blendlab-perception"];

fn forbidden(name: &str) -> bool {
    NETWORK_AND_SHELL
        .iter()
        .any(|f| name == *f || name.starts_with(&format!("{f}-")) || name.starts_with(&format!("{f}_")))
}

/// Each package's id to its name and its non-dev dependencies' ids, from `cargo metadata`.
fn dependency_graph() -> (BTreeMap<String, String>, BTreeMap<String, Vec<String>>) {
    // Only this platform's dependencies: every platform's would need downloads (and a Windows
    // or Android crate is not what links here).
    let rustc = Command::new("rustc").arg("-vV").output().expect("rustc -vV");
    let host = String::from_utf8_lossy(&rustc.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_string))
        .expect("rustc names its host");
    let output = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--locked", "--offline", "--filter-platform", &host])
        .current_dir(repo_root())
        .output()
        .expect("cargo metadata runs");
    assert!(output.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&output.stderr));
    let metadata: serde_json::Value = serde_json::from_slice(&output.stdout).expect("cargo metadata prints JSON");
    let names = metadata["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| (p["id"].as_str().unwrap_or_default().to_string(), p["name"].as_str().unwrap_or_default().to_string()))
        .collect();
    let deps = metadata["resolve"]["nodes"]
        .as_array()
        .expect("resolve.nodes")
        .iter()
        .map(|node| {
            let linked = node["deps"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|d| d["dep_kinds"].as_array().into_iter().flatten().any(|k| k["kind"].as_str() != Some("dev")))
                .map(|d| d["pkg"].as_str().unwrap_or_default().to_string())
                .collect();
            (node["id"].as_str().unwrap_or_default().to_string(), linked)
        })
        .collect();
    (names, deps)
}

/// Every forbidden package `root` reaches, each with the chain that reaches it.
fn forbidden_reached(root: &str) -> Vec<String> {
    let (names, deps) = dependency_graph();
    let Some(start) = names.iter().find(|(_, n)| n.as_str() == root).map(|(id, _)| id.clone()) else {
        panic!("no package `{root}` in the workspace");
    };
    let mut chains = BTreeMap::from([(start.clone(), vec![root.to_string()])]);
    let mut queue = vec![start];
    let mut found = BTreeSet::new();
    while let Some(id) = queue.pop() {
        for dep in deps.get(&id).into_iter().flatten() {
            if chains.contains_key(dep) {
                continue;
            }
            let mut chain = chains[&id].clone();
            let name = names.get(dep).cloned().unwrap_or_default();
            chain.push(name.clone());
            if forbidden(&name) {
                found.insert(chain.join(" -> "));
            }
            chains.insert(dep.clone(), chain);
            queue.push(dep.clone());
        }
    }
    found.into_iter().collect()
}

#[test]
fn the_sync_core_never_depends_on_the_network_or_the_shell() {
    let offending: Vec<String> = SYNC_CORE.iter().flat_map(|p| forbidden_reached(p)).collect();
    assert!(offending.is_empty(), "the sync core reaches packages it must not:\n{}", offending.join("\n"));
}

#[test]
fn the_shell_does_depend_on_the_network() {
    // The guard above is only worth something if it sees what it looks for where it is.
    let reached = forbidden_reached("blendlab-orchestrator");
    for name in NETWORK_AND_SHELL {
        assert!(reached.iter().any(|chain| chain.split(" -> ").any(|n| n == name)), "{name} not seen in {reached:?}");
    }
}

/// Every crate root of the workspace (the binary's own modules under `cli/` included).
const CRATE_ROOTS: [&str; 10] = [
    "rng/src/lib.rs",
    "env/src/lib.rs",
    "agents/src/lib.rs",
    "perception/src/lib.rs",
    "core/src/lib.rs",
    "orchestrator/src/lib.rs",
    "orchestrator/src/main.rs",
    "build-support/src/lib.rs",
    "tests/src/lib.rs",
    "orchestrator/examples/learner_tune.rs",
];

#[test]
fn no_crate_has_an_import_cycle_between_its_modules() {
    let mut report = Vec::new();
    for root in CRATE_ROOTS {
        let graph = ModGraph::read(&repo_root().join(root)).expect(root);
        for cycle in graph.cycles() {
            let names: Vec<String> =
                cycle.iter().map(|m| if m.is_empty() { "<root>".into() } else { m.join("::") }).collect();
            report.push(format!("{root}: {}", names.join(" <-> ")));
        }
    }
    assert!(report.is_empty(), "import cycles (each a set of modules that reach each other):\n{}", report.join("\n"));
}

#[test]
fn the_cycle_check_sees_the_modules_and_imports_that_exist() {
    let graph = ModGraph::read(&repo_root().join("core/src/lib.rs")).expect("core");
    let m = |s: &str| s.split("::").map(str::to_string).collect::<Vec<_>>();
    assert!(graph.files.contains_key(&m("subjects::trial")), "{:?}", graph.files.keys());
    assert!(
        graph.edges[&m("session")].contains(&m("protocol")),
        "session names the protocol: {:?}",
        graph.edges[&m("session")]
    );
}

/// `2 KiB`, `4 MiB`, `-`.
fn size_bytes(text: &str) -> Option<usize> {
    let (n, unit) = text.trim().split_once(' ')?;
    let n: usize = n.parse().ok()?;
    match unit {
        "KiB" => Some(n * 1024),
        "MiB" => Some(n * 1024 * 1024),
        _ => None,
    }
}

#[test]
fn the_key_table_in_architecture_md_is_the_key_space() {
    use blendlab_core::keyspace::{Stream, limits, selfcheck};
    let text = std::fs::read_to_string(repo_root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    // key -> (first payload type named, max size)
    let table: BTreeMap<String, (String, Option<usize>)> = text
        .lines()
        .filter(|l| l.starts_with("| `blendlab/"))
        .map(|line| {
            let cells: Vec<&str> = line.trim_matches('|').split(" | ").map(str::trim).collect();
            assert_eq!(cells.len(), 4, "a key row has four cells: {line}");
            let key = cells[0].trim_matches('`').to_string();
            let payload = cells[2].split('`').nth(1).unwrap_or(cells[2]).to_string();
            (key, (payload, size_bytes(cells[3])))
        })
        .collect();
    let mut expected: BTreeMap<String, (String, Option<usize>)> =
        Stream::ALL.into_iter().map(|s| (s.template(), (s.spec().payload.to_string(), s.spec().max_bytes))).collect();
    for key in [selfcheck::MESSAGE, selfcheck::ECHO] {
        expected.insert(key.to_string(), ("SelfcheckPing".into(), Some(limits::CLOCK)));
    }
    let missing: Vec<&String> = expected.keys().filter(|k| !table.contains_key(*k)).collect();
    let extra: Vec<&String> = table.keys().filter(|k| !expected.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "not in the table: {missing:?}; not in the key space: {extra:?}");
    for (key, want) in &expected {
        assert_eq!(&table[key], want, "{key}: (payload, max size) in ARCHITECTURE.md against the key space");
    }
}

/// Lines of a crate's sources outside their `#[cfg(test)] mod tests` (at the end of a file).
fn lines_outside_tests(dir: &std::path::Path) -> usize {
    let mut total = 0;
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        for entry in std::fs::read_dir(&dir).expect("sources").flatten() {
            let path = entry.path();
            if path.is_dir() {
                pending.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let text = std::fs::read_to_string(&path).expect("source");
                let code = text.find("#[cfg(test)]\nmod tests").map_or(text.as_str(), |at| &text[..at]);
                total += code.lines().count();
            }
        }
    }
    total
}

#[test]
fn the_shell_stays_a_shell() {
    // Issue 18's bar: what needs no network belongs in the core (14.4k lines here before it).
    let lines = lines_outside_tests(&repo_root().join("orchestrator/src"));
    assert!(lines > 5_000, "orchestrator/src read: {lines} lines");
    assert!(
        lines < 11_000,
        "orchestrator/src has {lines} lines outside tests (bar: 11,000): move what needs no network to core/"
    );
}
