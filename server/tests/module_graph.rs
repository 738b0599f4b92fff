//! The server's files form no import cycle.
//!
//! Reads `src/**/*.rs`, resolves every `crate::…`, `super::…` and `self::…` path (in `use`
//! trees and inline) to the file that defines the item, following `pub use` re-exports, and
//! fails with the cycle when one file's dependencies lead back to it. A module's own
//! `mod.rs` (or `lib.rs`) declaring and re-exporting its children is not a dependency on
//! them; inline `#[cfg(test)]` modules are ignored (test code may reach anywhere).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// Module path of a source file relative to `src/` (`a/b.rs` → [a, b], `a/mod.rs` → [a]).
fn module_path(rel: &Path) -> Option<Vec<String>> {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    if parts.first().is_some_and(|p| p == "bin") {
        return None; // binaries are separate crates
    }
    let last = parts.pop()?;
    let stem = last.strip_suffix(".rs")?;
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    Some(parts)
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read src") {
        let p = e.expect("dir entry").path();
        if p.is_dir() {
            files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The file's text without comments, string literals and inline test modules.
fn code(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("//") {
            continue;
        }
        out.push_str(line.split(" //").next().unwrap_or(""));
        out.push('\n');
    }
    // Inline test modules come last in this code base; cut from the first one.
    if let Some(i) = out.find("#[cfg(test)]\nmod ") {
        out.truncate(i);
    }
    let mut cleaned = String::with_capacity(out.len());
    let mut in_str = false;
    let mut prev = ' ';
    for c in out.chars() {
        if c == '"' && prev != '\\' && prev != '\'' {
            in_str = !in_str;
        } else if !in_str {
            cleaned.push(c);
        }
        prev = if prev == '\\' && c == '\\' { ' ' } else { c };
    }
    cleaned
}

/// A path of a `use` tree and the name it makes visible.
type UsePath = (Vec<String>, String);

/// Expands a `use` tree (`a::{b, c::{d as e}, f::*}`) into (path, visible name) pairs.
fn expand(tree: &str, prefix: &mut Vec<String>, out: &mut Vec<UsePath>) {
    let tree = tree.trim();
    if let Some(open) = tree.find('{') {
        let head: Vec<String> = tree[..open]
            .split("::")
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect();
        let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
        let n = prefix.len();
        prefix.extend(head);
        let (mut depth, mut start) = (0, 0);
        for (i, c) in inner.char_indices() {
            match c {
                '{' => depth += 1,
                '}' => depth -= 1,
                ',' if depth == 0 => {
                    expand(&inner[start..i], prefix, out);
                    start = i + 1;
                }
                _ => {}
            }
        }
        expand(&inner[start..], prefix, out);
        prefix.truncate(n);
        return;
    }
    if tree.is_empty() {
        return;
    }
    let (path, alias) = match tree.split_once(" as ") {
        Some((p, a)) => (p.trim(), Some(a.trim().to_string())),
        None => (tree, None),
    };
    let mut full = prefix.clone();
    full.extend(path.split("::").map(str::trim).map(String::from));
    let name = alias.unwrap_or_else(|| full.last().cloned().unwrap_or_default());
    out.push((full, name));
}

/// `use` statements of a file: (is `pub`, expanded paths).
fn uses(code: &str) -> Vec<(bool, Vec<UsePath>)> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find("use ") {
        let before = &rest[..i];
        let boundary = before
            .chars()
            .last()
            .is_none_or(|c| c.is_whitespace() || c == ';' || c == '{' || c == '}');
        let after = &rest[i + 4..];
        let Some(end) = after.find(';') else { break };
        if boundary {
            let line_start = before.rfind('\n').map(|j| j + 1).unwrap_or(0);
            let is_pub = before[line_start..].trim().starts_with("pub");
            let mut paths = Vec::new();
            expand(&after[..end], &mut Vec::new(), &mut paths);
            out.push((is_pub, paths));
        }
        rest = &after[end..];
    }
    out
}

/// Inline paths (`crate::a::b`, `super::x`, `self::y`) in code.
fn inline_paths(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    for root in ["crate::", "super::", "self::"] {
        let mut from = 0;
        while let Some(i) = code[from..].find(root) {
            let at = from + i;
            from = at + root.len();
            if at > 0 && (bytes[at - 1].is_ascii_alphanumeric() || bytes[at - 1] == b'_') {
                continue;
            }
            let mut j = at;
            while j < bytes.len()
                && (bytes[j].is_ascii_alphanumeric() || bytes[j] == b'_' || bytes[j] == b':')
            {
                j += 1;
            }
            let segs: Vec<String> = code[at..j]
                .split("::")
                .filter(|s| !s.is_empty())
                .map(String::from)
                .collect();
            out.push(segs);
        }
    }
    out
}

struct Graph {
    /// Module path → file.
    modules: BTreeMap<Vec<String>, PathBuf>,
    /// Per file: re-exported name → absolute path.
    reexports: HashMap<PathBuf, HashMap<String, Vec<String>>>,
}

impl Graph {
    /// Absolute module path of `segs` as written in the module `here`.
    fn absolute(&self, here: &[String], segs: &[String]) -> Option<Vec<String>> {
        let mut cur: Vec<String> = here.to_vec();
        let mut it = segs.iter().peekable();
        match it.peek().map(|s| s.as_str()) {
            Some("crate") => {
                cur.clear();
                it.next();
            }
            Some("super") | Some("self") => {
                while let Some(s) = it.peek() {
                    match s.as_str() {
                        "super" => {
                            cur.pop()?;
                        }
                        "self" => {}
                        _ => break,
                    }
                    it.next();
                }
            }
            _ => {
                // A path relative to this module: only a child module counts.
                let first = it.peek()?.to_string();
                let mut child = cur.clone();
                child.push(first);
                if !self.modules.contains_key(&child) {
                    return None;
                }
            }
        }
        cur.extend(it.cloned());
        Some(cur)
    }

    /// The file defining the item at an absolute path (re-exports followed).
    fn resolve(&self, abs: &[String], depth: usize) -> Option<PathBuf> {
        let k = (0..=abs.len())
            .rev()
            .find(|&k| self.modules.contains_key(&abs[..k]))?;
        let file = self.modules[&abs[..k]].clone();
        if depth < 8 && k < abs.len() {
            if let Some(target) = self.reexports.get(&file).and_then(|m| m.get(&abs[k])) {
                let mut t = target.clone();
                t.extend(abs[k + 1..].iter().cloned());
                if let Some(f) = self.resolve(&t, depth + 1) {
                    return Some(f);
                }
            }
        }
        Some(file)
    }
}

#[test]
fn server_files_have_no_import_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut all = Vec::new();
    files(&src, &mut all);
    let mut graph = Graph {
        modules: BTreeMap::new(),
        reexports: HashMap::new(),
    };
    let mut sources = Vec::new();
    for f in &all {
        let rel = f.strip_prefix(&src).expect("under src").to_path_buf();
        let Some(m) = module_path(&rel) else { continue };
        let text = code(&std::fs::read_to_string(f).expect("read"));
        graph.modules.insert(m.clone(), rel.clone());
        sources.push((rel, m, text));
    }
    for (rel, m, text) in &sources {
        let mut map = HashMap::new();
        for (is_pub, paths) in uses(text) {
            if !is_pub {
                continue;
            }
            for (p, name) in paths {
                if name != "*" {
                    if let Some(abs) = graph.absolute(m, &p) {
                        map.insert(name, abs);
                    }
                }
            }
        }
        graph.reexports.insert(rel.clone(), map);
    }

    let mut edges: BTreeMap<PathBuf, BTreeSet<PathBuf>> = BTreeMap::new();
    for (rel, m, text) in &sources {
        let is_parent = matches!(
            rel.file_name().and_then(|n| n.to_str()),
            Some("mod.rs") | Some("lib.rs")
        );
        let mut paths: Vec<Vec<String>> = uses(text)
            .into_iter()
            .flat_map(|(_, ps)| ps.into_iter().map(|(p, _)| p))
            .collect();
        paths.extend(inline_paths(text));
        let deps = edges.entry(rel.clone()).or_default();
        for p in paths {
            let Some(abs) = graph.absolute(m, &p) else {
                continue;
            };
            let Some(target) = graph.resolve(&abs, 0) else {
                continue;
            };
            let target_mod = sources
                .iter()
                .find(|(r, _, _)| *r == target)
                .map(|(_, tm, _)| tm.clone())
                .unwrap_or_default();
            let below = target_mod.len() > m.len() && target_mod.starts_with(m);
            if target == *rel || target_mod.is_empty() || (is_parent && below) {
                continue;
            }
            deps.insert(target);
        }
    }

    // Depth-first search for a back edge.
    fn visit(
        n: &PathBuf,
        edges: &BTreeMap<PathBuf, BTreeSet<PathBuf>>,
        state: &mut HashMap<PathBuf, u8>,
        stack: &mut Vec<PathBuf>,
        cycles: &mut Vec<String>,
    ) {
        state.insert(n.clone(), 1);
        stack.push(n.clone());
        for m in edges.get(n).into_iter().flatten() {
            match state.get(m).copied().unwrap_or(0) {
                0 => visit(m, edges, state, stack, cycles),
                1 => {
                    let i = stack.iter().position(|s| s == m).expect("on stack");
                    let names: Vec<String> = stack[i..]
                        .iter()
                        .chain(std::iter::once(m))
                        .map(|p| p.display().to_string())
                        .collect();
                    cycles.push(names.join(" → "));
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.clone(), 2);
    }
    let mut state = HashMap::new();
    let mut cycles = Vec::new();
    for n in edges.keys() {
        if state.get(n).copied().unwrap_or(0) == 0 {
            visit(n, &edges, &mut state, &mut Vec::new(), &mut cycles);
        }
    }
    assert!(
        cycles.is_empty(),
        "import cycles between files of server/src:\n  {}",
        cycles.join("\n  ")
    );
    // The check must see the graph: the agent depends on the trainer and the planner.
    let agent = edges
        .get(Path::new("agent.rs"))
        .expect("agent.rs is in the graph");
    assert!(
        agent.iter().any(|p| p.starts_with("planning")),
        "the resolver lost agent.rs's dependencies: {agent:?}"
    );
}
