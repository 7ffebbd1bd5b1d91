//! The crate's dependencies point one way (docs/architecture.md): no module's code
//! names a module of a higher layer. Read off the sources: every `crate::<module>`
//! outside comments and `#[cfg(test)]` blocks.

use std::collections::BTreeSet;
use std::path::Path;

/// The layers, lowest first; a module may use its own layer and those below.
const LAYERS: &[&[&str]] = &[
    &[
        "rng",
        "simd",
        "columns",
        "cpu",
        "budget",
        "alloc_count",
        "provenance",
    ],
    &["filter"],
    &["envs"],
    &["policy", "reference", "rollout"],
    &["testbed"],
    &["runner", "counters"],
    &["harness", "rl", "benchmark"],
];

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

/// The top-level modules `source` names through `crate::`, comments and test
/// modules left out.
fn uses(source: &str) -> BTreeSet<String> {
    let code = source.split("#[cfg(test)]").next().unwrap_or("");
    let mut out = BTreeSet::new();
    for line in code.lines() {
        let line = line.split("//").next().unwrap_or("");
        let mut rest = line;
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            out.insert(name);
        }
    }
    out
}

fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn no_module_uses_a_module_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    let mut upward = Vec::new();
    let mut checked = 0;
    for file in &files {
        let rel = file.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let top = top.trim_end_matches(".rs");
        let Some(own) = layer_of(top) else {
            continue; // lib.rs, main.rs and the CLI sit above every layer.
        };
        checked += 1;
        for used in uses(&std::fs::read_to_string(file).unwrap()) {
            if let Some(layer) = layer_of(&used)
                && layer > own
            {
                upward.push(format!("{} uses crate::{used}", rel.display()));
            }
        }
    }
    assert!(checked > 50, "only {checked} files read");
    assert!(upward.is_empty(), "upward dependencies: {upward:#?}");
}

#[test]
fn the_reader_finds_uses_and_skips_comments_and_tests() {
    let text = "use crate::filter::X;\n// crate::harness in a comment\nfn f() { crate::rng::stream(1, 2); }\n#[cfg(test)]\nmod tests { use crate::rl::Y; }";
    let found: Vec<String> = uses(text).into_iter().collect();
    assert_eq!(found, ["filter", "rng"]);
}
