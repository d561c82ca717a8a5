//! The module graph of a crate, read from its sources: which module's code names which other
//! module (`use` trees and inline paths through `crate::`, `self::`, `super::` or a child
//! module's name). Enough of Rust's path rules for this workspace's code, not a compiler: it
//! follows `mod x;` declarations from the crate root, leaves `#[cfg(test)]` modules out (tests
//! are not architecture), and resolves a path to the deepest module it names.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A module as its path from the crate root (`["station", "link"]`; the root is `[]`).
pub type ModPath = Vec<String>;

#[derive(Debug, Default)]
pub struct ModGraph {
    /// Every module with its source file.
    pub files: BTreeMap<ModPath, PathBuf>,
    /// Module -> the modules its code names.
    pub edges: BTreeMap<ModPath, BTreeSet<ModPath>>,
}

impl ModGraph {
    /// Reads the crate whose root file is `root` (`src/lib.rs`, `src/main.rs`).
    pub fn read(root: &Path) -> std::io::Result<Self> {
        let mut graph = Self::default();
        let mut sources = BTreeMap::new();
        let mut pending = vec![(Vec::new(), root.to_path_buf())];
        while let Some((module, file)) = pending.pop() {
            let text = strip_test_modules(&strip_comments(&std::fs::read_to_string(&file)?));
            let dir = module_dir(&file, module.is_empty());
            for child in declared_modules(&text) {
                let candidates = [dir.join(format!("{child}.rs")), dir.join(&child).join("mod.rs")];
                let Some(found) = candidates.into_iter().find(|p| p.is_file()) else {
                    return Err(std::io::Error::other(format!("{}: `mod {child};` has no file", file.display())));
                };
                let mut path = module.clone();
                path.push(child);
                pending.push((path, found));
            }
            graph.files.insert(module.clone(), file);
            sources.insert(module, text);
        }
        for (module, text) in &sources {
            let mut targets = BTreeSet::new();
            for path in named_paths(text) {
                if let Some(target) = graph.resolve(module, &path)
                    && &target != module
                {
                    targets.insert(target);
                }
            }
            graph.edges.insert(module.clone(), targets);
        }
        Ok(graph)
    }

    fn children(&self, module: &ModPath) -> BTreeSet<String> {
        self.files
            .keys()
            .filter(|m| m.len() == module.len() + 1 && m.starts_with(module))
            .filter_map(|m| m.last().cloned())
            .collect()
    }

    /// The deepest module a path names, from the module it is written in.
    fn resolve(&self, from: &ModPath, segments: &[String]) -> Option<ModPath> {
        let (mut base, rest) = match segments.first().map(String::as_str) {
            Some("crate") => (Vec::new(), &segments[1..]),
            Some("self") => (from.clone(), &segments[1..]),
            Some("super") => {
                let mut base = from.clone();
                let mut rest = segments;
                while rest.first().map(String::as_str) == Some("super") {
                    base.pop()?;
                    rest = &rest[1..];
                }
                (base, rest)
            }
            Some(first) if self.children(from).contains(first) => (from.clone(), segments),
            _ => return None,
        };
        for segment in rest {
            let mut next = base.clone();
            next.push(segment.clone());
            if !self.files.contains_key(&next) {
                break;
            }
            base = next;
        }
        Some(base)
    }

    /// Every cycle of the graph: its strongly connected components of more than one module.
    pub fn cycles(&self) -> Vec<Vec<ModPath>> {
        let mut tarjan = Tarjan::default();
        for module in self.files.keys() {
            if !tarjan.index.contains_key(module) {
                tarjan.visit(module, &self.edges);
            }
        }
        tarjan.components.into_iter().filter(|c| c.len() > 1).collect()
    }
}

/// Where a module's children live: beside a crate root or `mod.rs`, else in a folder of its name.
fn module_dir(file: &Path, is_root: bool) -> PathBuf {
    let parent = file.parent().map(Path::to_path_buf).unwrap_or_default();
    if is_root || file.file_name().is_some_and(|n| n == "mod.rs") {
        parent
    } else {
        parent.join(file.file_stem().unwrap_or_default())
    }
}

fn strip_comments(text: &str) -> String {
    text.lines()
        .map(|line| match line.find("//") {
            Some(i) if !line[..i].contains('"') => &line[..i],
            _ => line,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// `text` after a leading `pub`, `pub(crate)`, `pub(super)` or `pub(in path)`.
fn without_visibility(text: &str) -> &str {
    let Some(after) = text.strip_prefix("pub") else { return text };
    let after = after.trim_start();
    match after.strip_prefix('(') {
        Some(inner) => inner.find(')').map_or(after, |close| inner[close + 1..].trim_start()),
        None => after,
    }
}

/// Drops every module marked `#[cfg(test)]` (its braces counted, strings taken as they come).
fn strip_test_modules(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find("#[cfg(test)]") {
        out.push_str(&rest[..at]);
        let after = &rest[at + "#[cfg(test)]".len()..];
        let trimmed = after.trim_start();
        let is_module = without_visibility(trimmed).starts_with("mod ");
        let Some(open) = after.find('{').filter(|_| is_module) else {
            rest = after;
            continue;
        };
        if after[..open].contains(';') {
            rest = after;
            continue;
        }
        let mut depth = 0usize;
        let mut end = after.len();
        for (i, c) in after[open..].char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        end = open + i + 1;
                        break;
                    }
                }
                _ => {}
            }
        }
        rest = &after[end..];
    }
    out.push_str(rest);
    out
}

/// `mod x;` and `pub mod x;` (not inline `mod x { ... }` bodies, which stay in their file).
fn declared_modules(text: &str) -> Vec<String> {
    text.lines()
        .filter_map(|line| {
            let line = line.trim();
            let line = line.strip_prefix("pub(crate) ").or_else(|| line.strip_prefix("pub ")).unwrap_or(line);
            let name = line.strip_prefix("mod ")?.strip_suffix(';')?;
            Some(name.trim().to_string())
        })
        .collect()
}

/// Every path the code names: each leaf of each `use` tree, and each `a::b::c` elsewhere.
fn named_paths(text: &str) -> Vec<Vec<String>> {
    let mut paths = Vec::new();
    let mut rest = text;
    while let Some(at) = find_use(rest) {
        let tree_start = at + "use ".len();
        let Some(len) = rest[tree_start..].find(';') else { break };
        expand_use_tree(&rest[tree_start..tree_start + len], &mut Vec::new(), &mut paths);
        rest = &rest[tree_start + len..];
    }
    let bytes = text.as_bytes();
    let ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    let mut i = 0;
    while i < bytes.len() {
        if ident(bytes[i]) && (i == 0 || !ident(bytes[i - 1]) && bytes[i - 1] != b':') {
            let start = i;
            while i < bytes.len() && (ident(bytes[i]) || bytes[i] == b':') {
                i += 1;
            }
            let candidate = &text[start..i];
            if candidate.contains("::") {
                paths.push(candidate.split("::").filter(|s| !s.is_empty()).map(str::to_string).collect());
            }
        } else {
            i += 1;
        }
    }
    paths
}

/// The next `use` keyword at the start of a statement.
fn find_use(text: &str) -> Option<usize> {
    let mut from = 0;
    while let Some(i) = text[from..].find("use ") {
        let at = from + i;
        let before = text[..at].trim_end_matches(' ');
        if before.is_empty() || before.ends_with('\n') || before.ends_with("pub") || before.ends_with(')') {
            return Some(at);
        }
        from = at + 4;
    }
    None
}

fn expand_use_tree(tree: &str, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    let tree = tree.trim();
    if let Some(open) = tree.find('{') {
        let head: Vec<String> =
            tree[..open].split("::").map(str::trim).filter(|s| !s.is_empty()).map(str::to_string).collect();
        let depth = prefix.len();
        prefix.extend(head);
        let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
        for item in split_top_level(inner) {
            expand_use_tree(item, prefix, out);
        }
        prefix.truncate(depth);
        return;
    }
    let tree = tree.split(" as ").next().unwrap_or(tree).trim();
    if tree.is_empty() {
        return;
    }
    let mut path = prefix.clone();
    for segment in tree.split("::").map(str::trim).filter(|s| !s.is_empty()) {
        if segment != "self" || path.is_empty() {
            path.push(segment.to_string());
        }
    }
    out.push(path);
}

fn split_top_level(inner: &str) -> Vec<&str> {
    let (mut items, mut depth, mut start) = (Vec::new(), 0usize, 0);
    for (i, c) in inner.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth = depth.saturating_sub(1),
            ',' if depth == 0 => {
                items.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&inner[start..]);
    items
}

#[derive(Default)]
struct Tarjan {
    next: usize,
    index: BTreeMap<ModPath, usize>,
    low: BTreeMap<ModPath, usize>,
    stack: Vec<ModPath>,
    on_stack: BTreeSet<ModPath>,
    components: Vec<Vec<ModPath>>,
}

impl Tarjan {
    fn visit(&mut self, module: &ModPath, edges: &BTreeMap<ModPath, BTreeSet<ModPath>>) {
        self.index.insert(module.clone(), self.next);
        self.low.insert(module.clone(), self.next);
        self.next += 1;
        self.stack.push(module.clone());
        self.on_stack.insert(module.clone());
        for target in edges.get(module).into_iter().flatten() {
            if !self.index.contains_key(target) {
                self.visit(target, edges);
                let low = self.low[module].min(self.low[target]);
                self.low.insert(module.clone(), low);
            } else if self.on_stack.contains(target) {
                let low = self.low[module].min(self.index[target]);
                self.low.insert(module.clone(), low);
            }
        }
        if self.low[module] == self.index[module] {
            let mut component = Vec::new();
            while let Some(top) = self.stack.pop() {
                self.on_stack.remove(&top);
                let done = &top == module;
                component.push(top);
                if done {
                    break;
                }
            }
            component.sort();
            self.components.push(component);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paths(text: &str) -> Vec<String> {
        named_paths(text).into_iter().map(|p| p.join("::")).collect()
    }

    #[test]
    fn use_trees_expand_to_their_leaves() {
        let found = paths("use crate::protocol::{self, StudyKeys, limits::{A, B as C}};\n");
        for want in ["crate::protocol", "crate::protocol::StudyKeys", "crate::protocol::limits::A"] {
            assert!(found.contains(&want.to_string()), "{want} in {found:?}");
        }
        assert!(found.contains(&"crate::protocol::limits::B".to_string()), "{found:?}");
    }

    #[test]
    fn test_modules_are_left_out() {
        let text = "fn a() {}\n#[cfg(test)]\nmod tests {\n    fn b() { crate::x::y(); }\n}\nfn c() {}\n";
        let stripped = strip_test_modules(text);
        assert!(!stripped.contains("crate::x"), "{stripped}");
        assert!(stripped.contains("fn c()"), "{stripped}");
        for visibility in ["pub ", "pub(super) ", "pub(crate) ", "pub(in crate::sac) "] {
            let text = format!("#[cfg(test)]\n{visibility}mod tests {{\n    use crate::x::y;\n}}\nfn c() {{}}\n");
            let stripped = strip_test_modules(&text);
            assert!(!stripped.contains("crate::x"), "{visibility}: {stripped}");
            assert!(stripped.contains("fn c()"), "{visibility}: {stripped}");
        }
        let kept = strip_test_modules("#[cfg(test)]\npub fn helper() { crate::x::y(); }\n");
        assert!(kept.contains("crate::x"), "a test-only function is not a module: {kept}");
    }

    #[test]
    fn a_cycle_is_found_and_a_chain_is_not() {
        let m = |s: &str| vec![s.to_string()];
        let mut graph = ModGraph::default();
        for name in ["a", "b", "c"] {
            graph.files.insert(m(name), PathBuf::new());
        }
        graph.edges.insert(m("a"), [m("b")].into());
        graph.edges.insert(m("b"), [m("c")].into());
        assert!(graph.cycles().is_empty());
        graph.edges.insert(m("c"), [m("a")].into());
        assert_eq!(graph.cycles(), vec![vec![m("a"), m("b"), m("c")]]);
    }
}
