//! Docs are promises (STYLE §5, "Docs are tests"): every test a document cites by name exists.
//!
//! A cited test is a backticked snake_case name of six words or more (`a_full_disk_faults_the_rollout`),
//! optionally behind a module path (`supervisor::driver_disconnect_faults` counts by its last
//! segment) or shortened with an ellipsis at either end (`…a_lost_controller_as_a_disconnect`):
//! some `fn` in the workspace's Rust sources must have that name, end or start.

use std::path::{Path, PathBuf};

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Files under `dir` with extension `ext`, skipping build output and hidden directories.
fn files(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') || name == "target" || name == "pkg" {
            continue;
        }
        if path.is_dir() {
            files(&path, ext, out);
        } else if path.extension().is_some_and(|e| e == ext) {
            out.push(path);
        }
    }
}

/// Every `fn NAME` in the workspace's Rust sources.
fn function_names(root: &Path) -> Vec<String> {
    let mut sources = Vec::new();
    files(root, "rs", &mut sources);
    let mut names = Vec::new();
    for source in sources {
        let Ok(text) = std::fs::read_to_string(&source) else {
            continue;
        };
        let mut rest = text.as_str();
        while let Some(at) = rest.find("fn ") {
            let before = rest[..at].chars().next_back();
            rest = &rest[at + 3..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                continue;
            }
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                names.push(name);
            }
        }
    }
    names
}

/// How a document names a test: whole, or the part after or before an ellipsis.
#[derive(Debug, PartialEq)]
enum Citation {
    Whole(String),
    Ending(String),
    Beginning(String),
}

const ELLIPSIS: char = '…';

fn citations(markdown: &str) -> Vec<Citation> {
    let mut out = Vec::new();
    for (i, span) in markdown.split('`').enumerate() {
        if i % 2 == 0 {
            continue;
        }
        let last = span.rsplit("::").next().unwrap_or(span);
        let (core, citation): (&str, fn(String) -> Citation) =
            if let Some(rest) = last.strip_prefix(ELLIPSIS) {
                (rest, Citation::Ending)
            } else if let Some(rest) = last.strip_suffix(ELLIPSIS) {
                (rest, Citation::Beginning)
            } else {
                (last, Citation::Whole)
            };
        let core = core.trim_matches('_');
        let snake = !core.is_empty()
            && core.starts_with(|c: char| c.is_ascii_lowercase())
            && core
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if snake && core.split('_').count() >= 6 {
            out.push(citation(core.to_owned()));
        }
    }
    out
}

#[test]
fn citations_are_found_whole_after_a_module_path_and_around_an_ellipsis() {
    let found = citations(
        "`a_full_disk_faults_the_rollout_now` and `supervisor::driver_disconnect_faults_at_the_next_cycle`, \
         `…a_lost_controller_as_a_disconnect`, `a_protective_stop_faults_within_one_cycle_…`; \
         not `max_tool_force_n` nor `surgmoe eval`",
    );
    assert_eq!(
        found,
        vec![
            Citation::Whole("a_full_disk_faults_the_rollout_now".into()),
            Citation::Whole("driver_disconnect_faults_at_the_next_cycle".into()),
            Citation::Ending("a_lost_controller_as_a_disconnect".into()),
            Citation::Beginning("a_protective_stop_faults_within_one_cycle".into()),
        ]
    );
}

#[test]
fn every_test_a_doc_cites_exists() {
    let root = workspace_root();
    let functions = function_names(&root);
    assert!(
        functions.len() > 500,
        "only {} functions found",
        functions.len()
    );
    let mut documents = Vec::new();
    files(&root.join("docs"), "md", &mut documents);
    documents.push(root.join("README.md"));
    let mut cited = 0;
    let mut missing = Vec::new();
    for document in &documents {
        let markdown = std::fs::read_to_string(document).expect("a readable document");
        for citation in citations(&markdown) {
            cited += 1;
            let exists = match &citation {
                Citation::Whole(name) => functions.iter().any(|f| f == name),
                Citation::Ending(end) => functions.iter().any(|f| f.ends_with(end.as_str())),
                Citation::Beginning(start) => {
                    functions.iter().any(|f| f.starts_with(start.as_str()))
                }
            };
            if !exists {
                missing.push(format!("{}: {citation:?}", document.display()));
            }
        }
    }
    assert!(cited >= 20, "only {cited} test names cited in the docs");
    assert!(
        missing.is_empty(),
        "docs cite tests that do not exist:\n{}",
        missing.join("\n")
    );
}
