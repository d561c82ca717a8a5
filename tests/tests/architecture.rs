//! The workspace's layering, checked: the synchronous core never links the network, no crate's
//! modules import each other in a circle, the core's groups use only those below them, and the
//! codemap names every module.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use blendlab_tests::modgraph::ModGraph;
use blendlab_tests::repo_root;

/// Packages the sync core must never depend on, directly or through anything it uses.
const NETWORK_AND_SHELL: [&str; 5] = ["zenoh", "tokio", "rerun", "prometheus", "minifb"];
const SYNC_CORE: [&str; 5] =
    ["blendlab-core", "blendlab-env", "blendlab-agents", "blendlab-faces", "blendlab-perception"];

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
    reached(root, forbidden)
}

/// Every package matching `wanted` that `root` reaches, each with the chain that reaches it.
fn reached(root: &str, wanted: impl Fn(&str) -> bool) -> Vec<String> {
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
            if wanted(&name) {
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

/// The study core compiles while OpenCV's bindings are generated (the longest step of a fresh
/// build) only while it reaches neither OpenCV nor `perception`; the faces need no libtorch.
#[test]
fn the_core_and_the_faces_never_reach_the_vision_stack() {
    let vision = |name: &str| ["opencv", "opencv-binding-generator", "blendlab-perception"].contains(&name);
    let mut offending = reached("blendlab-core", vision);
    offending.extend(reached("blendlab-faces", |name| vision(name) || name == "tch" || name == "torch-sys"));
    assert!(offending.is_empty(), "reaches the vision stack:\n{}", offending.join("\n"));
    assert!(!reached("blendlab-perception", |name| name == "opencv").is_empty(), "the guard sees OpenCV where it is");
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
const CRATE_ROOTS: [&str; 11] = [
    "rng/src/lib.rs",
    "env/src/lib.rs",
    "agents/src/lib.rs",
    "faces/src/lib.rs",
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
        graph.edges[&m("run::session")].contains(&m("wire::protocol")),
        "the session names the protocol: {:?}",
        graph.edges[&m("run::session")]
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
    use blendlab_core::wire::keyspace::{Stream, limits, selfcheck};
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

/// The core's groups in the order its map (`core/src/lib.rs`'s `- `name`: ...` lines) lists them.
fn core_map() -> Vec<String> {
    let text = std::fs::read_to_string(repo_root().join("core/src/lib.rs")).expect("core/src/lib.rs");
    text.lines()
        .filter_map(|l| l.strip_prefix("//! - `"))
        .filter_map(|l| l.split_once('`').map(|(name, _)| name.to_string()))
        .collect()
}

#[test]
fn the_cores_map_lists_its_groups_and_each_uses_only_those_before_it() {
    let graph = ModGraph::read(&repo_root().join("core/src/lib.rs")).expect("core");
    let map = core_map();
    let top: BTreeSet<String> = graph.files.keys().filter(|m| m.len() == 1).map(|m| m[0].clone()).collect();
    assert_eq!(map.iter().cloned().collect::<BTreeSet<_>>(), top, "core/src/lib.rs's map against core's modules");
    assert_eq!(map.len(), top.len(), "a group listed twice in core/src/lib.rs: {map:?}");
    let rank = |m: &Vec<String>| map.iter().position(|g| *g == m[0]).expect("a listed group");
    let mut upward = Vec::new();
    for (from, targets) in graph.edges.iter().filter(|(m, _)| !m.is_empty()) {
        for to in targets.iter().filter(|t| !t.is_empty() && rank(t) > rank(from)) {
            upward.push(format!("{} uses {}", from.join("::"), to.join("::")));
        }
    }
    assert!(
        upward.is_empty(),
        "modules using a group listed after their own in core/src/lib.rs:\n{}",
        upward.join("\n")
    );
}

/// The text of ARCHITECTURE.md's codemap section whose heading starts with `heading`.
fn codemap_section(heading: &str) -> String {
    let text = std::fs::read_to_string(repo_root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let start = text.find(heading).unwrap_or_else(|| panic!("no `{heading}` in ARCHITECTURE.md"));
    let rest = &text[start + heading.len()..];
    rest[..rest.find("\n### ").unwrap_or(rest.len())].to_string()
}

/// Every module of the crate rooted at `root` that `section` never names, by its file
/// (`link.rs`, `station/link.rs`) or, for a folder's `mod.rs`, by its folder (`station/`).
fn unnamed_modules(root: &str, section: &str) -> Vec<String> {
    let graph = ModGraph::read(&repo_root().join(root)).expect(root);
    let src = repo_root().join(root).parent().expect("src").to_path_buf();
    graph
        .files
        .iter()
        .filter(|(module, _)| !module.is_empty())
        .filter_map(|(_, file)| {
            let relative = file.strip_prefix(&src).expect("under src").to_string_lossy().into_owned();
            let named = if relative.ends_with("mod.rs") {
                let folder = relative.trim_end_matches("mod.rs");
                let last = folder.trim_end_matches('/').rsplit('/').next().unwrap_or(folder);
                section.contains(&format!("`{folder}")) || section.contains(&format!("`{last}/`"))
            } else {
                let name = relative.rsplit('/').next().unwrap_or(&relative);
                section.contains(&format!("`{relative}`"))
                    || section.contains(&format!("`{name}`"))
                    || section.contains(&format!("/{name}`"))
            };
            (!named).then_some(relative)
        })
        .collect()
}

#[test]
fn the_codemap_names_every_module_of_the_core_and_the_shell() {
    let mut missing = Vec::new();
    let core = codemap_section("### `core/`");
    missing.extend(unnamed_modules("core/src/lib.rs", &core).into_iter().map(|m| format!("core/src/{m}")));
    let shell = codemap_section("### `orchestrator/`");
    for root in ["orchestrator/src/lib.rs", "orchestrator/src/main.rs"] {
        missing.extend(unnamed_modules(root, &shell).into_iter().map(|m| format!("orchestrator/src/{m}")));
    }
    assert!(missing.is_empty(), "modules ARCHITECTURE.md's codemap does not name:\n{}", missing.join("\n"));
}
