//! The server's module graph (ARCHITECTURE.md "Who may import whom"), read from the
//! source: every `crate::`/`super::` path of `server/src/**/*.rs` (use lines, inline
//! paths, paths inside macros and attributes such as `#[schema(value_type = …)]`) is an
//! arrow between two top-level modules (the files and directories directly under
//! `src/`; `lib.rs` and `main.rs` are the root and not a module). The tests fail naming
//! every import loop and every arrow that breaks a layer rule, with the file it is in.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};

use proc_macro2::{TokenStream, TokenTree};
use syn::visit::Visit;

/// An arrow `from → to` between top-level modules, with where it was seen (one place
/// per arrow: `file: path`).
type Graph = BTreeMap<String, BTreeMap<String, String>>;

fn src_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// The top-level modules: `src/x.rs` and `src/x/` (lib.rs, main.rs excluded).
fn top_modules(src: &Path) -> BTreeSet<String> {
    std::fs::read_dir(src)
        .expect("reading server/src")
        .filter_map(|e| {
            let e = e.ok()?;
            let name = e.file_name().into_string().ok()?;
            if e.file_type().ok()?.is_dir() {
                Some(name)
            } else {
                let stem = name.strip_suffix(".rs")?;
                (stem != "lib" && stem != "main").then(|| stem.to_string())
            }
        })
        .collect()
}

/// The module path of a source file: `run/manager.rs` → `[run, manager]`,
/// `run/mod.rs` → `[run]`.
fn module_path(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap_or_default();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" {
        parts.push(stem.to_string());
    }
    parts
}

struct Collector<'a> {
    /// The module the visitor is in (the file's, plus inline `mod x { … }`).
    here: Vec<String>,
    /// Every absolute path (segments after `crate`) referred to.
    found: &'a mut Vec<Vec<String>>,
}

impl Collector<'_> {
    /// `crate::a::b` → `[a, b]`; `super::x` resolved from here; anything else (an
    /// extern crate, a local name, `self::`) is not an arrow out of this module.
    fn resolve(&mut self, segs: &[String]) {
        let Some(first) = segs.first() else { return };
        let abs = match first.as_str() {
            "crate" => segs[1..].to_vec(),
            "super" => {
                let mut base = self.here.clone();
                let mut rest = segs;
                while rest.first().is_some_and(|s| s == "super") {
                    base.pop();
                    rest = &rest[1..];
                }
                base.extend(rest.iter().filter(|s| *s != "self").cloned());
                base
            }
            _ => return,
        };
        self.found.push(abs);
    }

    fn use_tree(&mut self, prefix: &mut Vec<String>, tree: &syn::UseTree) {
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(prefix, &p.tree);
                prefix.pop();
            }
            syn::UseTree::Name(n) => {
                prefix.push(n.ident.to_string());
                let segs = prefix.clone();
                self.resolve(&segs);
                prefix.pop();
            }
            syn::UseTree::Rename(r) => {
                prefix.push(r.ident.to_string());
                let segs = prefix.clone();
                self.resolve(&segs);
                prefix.pop();
            }
            syn::UseTree::Glob(_) => {
                let segs = prefix.clone();
                self.resolve(&segs);
            }
            syn::UseTree::Group(g) => {
                for t in &g.items {
                    self.use_tree(prefix, t);
                }
            }
        }
    }

    /// `crate :: a :: b` and `super :: x` token runs inside macro calls and attributes.
    fn tokens(&mut self, tokens: &TokenStream) {
        let trees: Vec<TokenTree> = tokens.clone().into_iter().collect();
        let mut i = 0;
        while i < trees.len() {
            match &trees[i] {
                TokenTree::Group(g) => self.tokens(&g.stream()),
                TokenTree::Ident(id) if id == "crate" || id == "super" => {
                    let mut segs = vec![id.to_string()];
                    let mut j = i + 1;
                    loop {
                        let colons = matches!(
                            (&trees.get(j), &trees.get(j + 1)),
                            (Some(TokenTree::Punct(a)), Some(TokenTree::Punct(b)))
                                if a.as_char() == ':' && b.as_char() == ':'
                        );
                        match (colons, trees.get(j + 2)) {
                            (true, Some(TokenTree::Ident(next))) => {
                                segs.push(next.to_string());
                                j += 3;
                            }
                            _ => break,
                        }
                    }
                    self.resolve(&segs);
                    i = j;
                    continue;
                }
                _ => {}
            }
            i += 1;
        }
    }
}

impl<'ast> Visit<'ast> for Collector<'_> {
    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        for a in &m.attrs {
            self.visit_attribute(a);
        }
        if let Some((_, items)) = &m.content {
            self.here.push(m.ident.to_string());
            for item in items {
                self.visit_item(item);
            }
            self.here.pop();
        }
    }

    fn visit_item_use(&mut self, u: &'ast syn::ItemUse) {
        self.use_tree(&mut Vec::new(), &u.tree);
    }

    fn visit_path(&mut self, p: &'ast syn::Path) {
        let segs: Vec<String> = p.segments.iter().map(|s| s.ident.to_string()).collect();
        self.resolve(&segs);
        syn::visit::visit_path(self, p);
    }

    fn visit_macro(&mut self, m: &'ast syn::Macro) {
        self.tokens(&m.tokens);
        syn::visit::visit_macro(self, m);
    }

    fn visit_meta_list(&mut self, m: &'ast syn::MetaList) {
        self.tokens(&m.tokens);
        syn::visit::visit_meta_list(self, m);
    }
}

/// The graph between server/src's top-level modules.
fn graph() -> (BTreeSet<String>, Graph) {
    graph_of(&src_dir())
}

/// The graph between the top-level modules of the source tree `src`, read from every
/// source file.
fn graph_of(src: &Path) -> (BTreeSet<String>, Graph) {
    let modules = top_modules(src);
    let mut graph: Graph = modules
        .iter()
        .map(|m| (m.clone(), BTreeMap::new()))
        .collect();
    for entry in walkdir::WalkDir::new(src) {
        let entry = entry.expect("walking server/src");
        let path = entry.path();
        if path.extension().is_none_or(|e| e != "rs") {
            continue;
        }
        let rel = path.strip_prefix(src).unwrap();
        let here = module_path(rel);
        let Some(from) = here.first().cloned().filter(|m| modules.contains(m)) else {
            continue; // lib.rs, main.rs: the root
        };
        let text = std::fs::read_to_string(path).expect("reading a source file");
        let file = syn::parse_file(&text)
            .unwrap_or_else(|e| panic!("{}: does not parse: {e}", rel.display()));
        let mut found = Vec::new();
        Collector {
            here,
            found: &mut found,
        }
        .visit_file(&file);
        for abs in found {
            let Some(to) = abs.first().filter(|m| modules.contains(*m)) else {
                continue; // an item of the root (`crate::AppState`)
            };
            if *to == from {
                continue;
            }
            graph
                .get_mut(&from)
                .unwrap()
                .entry(to.clone())
                .or_insert_with(|| format!("{}: crate::{}", rel.display(), abs.join("::")));
        }
    }
    (modules, graph)
}

/// The shortest way from `start` back to itself, if any.
fn cycle_through(graph: &Graph, start: &str) -> Option<Vec<String>> {
    let mut prev: BTreeMap<String, String> = BTreeMap::new();
    let mut queue: VecDeque<String> = VecDeque::new();
    for next in graph[start].keys() {
        if next == start {
            return Some(vec![start.to_string()]);
        }
        if !prev.contains_key(next) {
            prev.insert(next.clone(), start.to_string());
            queue.push_back(next.clone());
        }
    }
    while let Some(m) = queue.pop_front() {
        for next in graph[&m].keys() {
            if next == start {
                let mut path = vec![m.clone()];
                let mut at = m.clone();
                while let Some(p) = prev.get(&at) {
                    if p == start {
                        break;
                    }
                    path.push(p.clone());
                    at = p.clone();
                }
                path.push(start.to_string());
                path.reverse();
                return Some(path);
            }
            if !prev.contains_key(next) {
                prev.insert(next.clone(), m.clone());
                queue.push_back(next.clone());
            }
        }
    }
    None
}

/// Every import loop, each once (rotated to start at its least module), each arrow
/// with the place it comes from.
fn cycles(graph: &Graph) -> Vec<String> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for m in graph.keys() {
        let Some(mut c) = cycle_through(graph, m) else {
            continue;
        };
        let min = (0..c.len()).min_by_key(|&i| c[i].clone()).unwrap();
        c.rotate_left(min);
        if !seen.insert(c.clone()) {
            continue;
        }
        let arrows: Vec<String> = (0..c.len())
            .map(|i| {
                let (a, b) = (&c[i], &c[(i + 1) % c.len()]);
                format!("    {a} → {b}   ({})", graph[a][b])
            })
            .collect();
        out.push(format!(
            "{} → {}\n{}",
            c.join(" → "),
            c[0],
            arrows.join("\n")
        ));
    }
    out
}

/// The HTTP edge: routers, handlers, extractors, the guard, the OpenAPI document, the
/// page. Nothing inner imports these.
const EDGE: &[&str] = &[
    "api",
    "error",
    "guard",
    "http",
    "openapi",
    "station_view",
    "table_api",
    "web",
];

/// Domain modules that also hold their own routes (`handover/routes.rs`,
/// `ledger/routes.rs`, planning's handlers): of the edge they may import only its
/// shared vocabulary, `error` (`ApiError`, `JsonBody`, `parse_id`).
const WITH_ROUTES: &[&str] = &["handover", "ledger", "planning"];

#[test]
fn no_module_imports_one_that_imports_it_back() {
    let (_, graph) = graph();
    let found = cycles(&graph);
    assert!(
        found.is_empty(),
        "import loops between the top-level modules of server/src (ARCHITECTURE.md \"Who \
         may import whom\"):\n{}",
        found.join("\n")
    );
}

#[test]
fn the_layers_hold() {
    let (modules, graph) = graph();
    // Every module named by the rules exists (a rename must update them).
    for m in EDGE.iter().chain(WITH_ROUTES).chain(&["model", "storage"]) {
        assert!(modules.contains(*m), "no module {m} in server/src");
    }
    let mut broken = Vec::new();
    let mut check = |from: &str, allowed: &dyn Fn(&str) -> bool, rule: &str| {
        for (to, at) in &graph[from] {
            if !allowed(to) {
                broken.push(format!("{from} → {to} ({at}): {rule}"));
            }
        }
    };
    check(
        "model",
        &|_| false,
        "model is the leaf: it imports nothing of the server",
    );
    check("storage", &|to| to == "model", "storage imports only model");
    for m in &modules {
        if EDGE.contains(&m.as_str()) {
            continue;
        }
        let with_routes = WITH_ROUTES.contains(&m.as_str());
        check(
            m,
            &|to| !EDGE.contains(&to) || (with_routes && to == "error"),
            if with_routes {
                "a module with its own routes imports only `error` of the HTTP edge"
            } else {
                "inner modules import nothing of the HTTP edge"
            },
        );
    }
    assert!(
        broken.is_empty(),
        "layer rules broken:\n{}",
        broken.join("\n")
    );
}

/// The checker itself finds what it must: a loop through an inline path, a `use`
/// group and `super::`, and reads attributes.
#[test]
fn the_checker_sees_use_groups_inline_paths_super_and_attributes() {
    let file: syn::File = syn::parse_str(
        r#"
        use crate::{a::X, b::{self, Y}};
        fn f() { let _ = crate::c::g(); tracing::info!("{}", crate::d::h()); }
        #[schema(value_type = crate::e::T)]
        struct S;
        mod inner { use super::super::f::Z; }
        "#,
    )
    .unwrap();
    let mut found = Vec::new();
    Collector {
        here: vec!["run".into(), "manager".into()],
        found: &mut found,
    }
    .visit_file(&file);
    let tops: BTreeSet<String> = found.iter().filter_map(|p| p.first().cloned()).collect();
    // `super::super` from run::manager::inner is run.
    let expected: BTreeSet<String> = ["a", "b", "c", "d", "e", "run"].map(String::from).into();
    assert_eq!(tops, expected, "{found:?}");
    assert!(found.contains(&vec!["run".into(), "f".into(), "Z".into()]));

    let g: Graph = [
        ("a", vec!["b"]),
        ("b", vec!["c"]),
        ("c", vec!["a"]),
        ("d", vec!["a"]),
    ]
    .into_iter()
    .map(|(m, to)| {
        (
            m.to_string(),
            to.into_iter()
                .map(|t| (t.to_string(), "x".to_string()))
                .collect(),
        )
    })
    .collect();
    let found = cycles(&g);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].starts_with("a → b → c → a"), "{found:?}");
}

/// End to end on a tiny source tree written out: a loop `a → b → a` through a `use` in
/// a file and an inline path in a directory module's submodule is found, with the files
/// it comes from; the same tree without the back arrow has none.
#[test]
fn a_synthetic_tree_with_a_loop_fails_and_without_it_passes() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    let write = |rel: &str, text: &str| {
        let p = src.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    };
    write(
        "lib.rs",
        "pub mod a; pub mod b; pub mod c; use crate::a::A;",
    );
    write("a.rs", "use crate::b::deep::B;\npub struct A;");
    write("b/mod.rs", "pub mod deep;");
    write(
        "b/deep.rs",
        "pub struct B;\npub fn f() -> usize { std::mem::size_of::<crate::a::A>() }",
    );
    write("c.rs", "use crate::a::A; use super::b::deep::B;");
    let (modules, g) = graph_of(src);
    assert_eq!(modules, ["a", "b", "c"].map(String::from).into());
    let found = cycles(&g);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].starts_with("a → b → a\n"), "{found:?}");
    assert!(
        found[0].contains("a → b   (a.rs: crate::b::deep::B)"),
        "{found:?}"
    );
    assert!(
        found[0].contains("b → a   (b/deep.rs: crate::a::A)"),
        "{found:?}"
    );
    // c imports both and nothing imports c: an arrow, not a loop.
    assert_eq!(g["c"].keys().cloned().collect::<Vec<_>>(), ["a", "b"]);

    write("b/deep.rs", "pub struct B;");
    let (_, g) = graph_of(src);
    assert!(cycles(&g).is_empty(), "{:?}", cycles(&g));
}
