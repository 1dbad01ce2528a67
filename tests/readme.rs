//! No stale statements in the README and docs/*.md: every `tbac`
//! subcommand and every `--flag` of `tbac`, `tbacd` and `tbac-sim` they
//! name exists (read from the binaries' `--help`, and the hidden manual
//! options by running them), every repository path they name
//! (`config/…`, `docs/…`, `tests/…`, `src/…`, `systemd/…`, `benches/…`)
//! and every relative link (and its #anchor) exists, and every
//! configuration key they name (`table.key`, `[table] key`, the keys of a
//! ```toml block) is accepted by the daemon's configuration or by a
//! scenario file (probed through their serde structs, which refuse
//! unknown keys by name).

#![allow(clippy::unwrap_used, clippy::panic)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use tbac::config::RawDaemon;
use tbac::sim::RawScenario;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The options and subcommands of the three binaries.
struct Cli {
    /// `tbac`'s subcommands and each one's long flags ("" for the top level).
    tbac: BTreeMap<String, BTreeSet<String>>,
    tbacd: BTreeSet<String>,
    sim: BTreeSet<String>,
}

fn help(bin: &str, args: &[&str]) -> String {
    let out = Command::new(bin).args(args).output().unwrap();
    assert!(out.status.success(), "{bin} {args:?}: {out:?}");
    String::from_utf8(out.stdout).unwrap()
}

/// The long flags that `--help` defines (on lines starting with `-`).
fn flags(help: &str) -> BTreeSet<String> {
    help.lines()
        .map(str::trim_start)
        .filter(|l| l.starts_with('-'))
        .flat_map(|l| {
            l.split([' ', ',', '='])
                .take_while(|t| t.starts_with('-') || t.is_empty())
                .filter(|t| t.starts_with("--"))
                .map(str::to_owned)
                .collect::<Vec<_>>()
        })
        .collect()
}

/// The subcommands listed under `Commands:`.
fn subcommands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|s| *s != "help")
        .map(str::to_owned)
        .collect()
}

fn cli() -> Cli {
    let tbac_bin = env!("CARGO_BIN_EXE_tbac");
    let top = help(tbac_bin, &["--help"]);
    let mut tbac = BTreeMap::new();
    tbac.insert(String::new(), flags(&top));
    for sub in subcommands(&top) {
        let f = flags(&help(tbac_bin, &[&sub, "--help"]));
        tbac.insert(sub, f);
    }
    let mut tbacd = flags(&help(env!("CARGO_BIN_EXE_tbacd"), &["--help"]));
    let mut sim = flags(&help(env!("CARGO_BIN_EXE_tbac-sim"), &["--help"]));
    assert!(tbac.contains_key("step") && tbacd.contains("--config") && sim.contains("--scenario"));

    // The hidden manual options (docs/tools.md): they exist if they write
    // the pages and completions.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    for (bin, args, page) in [
        (tbac_bin, vec!["manual", "--out", out], "tbac.1"),
        (
            env!("CARGO_BIN_EXE_tbacd"),
            vec!["--manual", out],
            "tbacd.8",
        ),
        (
            env!("CARGO_BIN_EXE_tbac-sim"),
            vec!["--manual", out],
            "tbac-sim.1",
        ),
    ] {
        let status = Command::new(bin).args(&args).status().unwrap();
        assert!(status.success(), "{bin} {args:?}");
        let text = std::fs::read_to_string(dir.path().join(page)).unwrap();
        assert!(text.contains(".TH"), "{page}: {text}");
        let name = page.split('.').next().unwrap();
        assert!(dir.path().join(format!("{name}.bash")).exists());
        assert!(dir.path().join(format!("_{name}")).exists());
        assert!(dir.path().join(format!("{name}.fish")).exists());
    }
    tbac.insert(
        "manual".to_owned(),
        ["--out", "--help"].map(str::to_owned).into(),
    );
    tbacd.insert("--manual".to_owned());
    sim.insert("--manual".to_owned());
    Cli { tbac, tbacd, sim }
}

/// README.md and docs/*.md, with their paths relative to the root.
fn documents() -> Vec<(PathBuf, String)> {
    let root = Path::new(ROOT);
    let mut docs = vec![PathBuf::from("README.md")];
    let mut pages: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .map(|p| p.strip_prefix(root).unwrap().to_owned())
        .collect();
    pages.sort();
    docs.extend(pages);
    docs.into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(root.join(&p)).unwrap();
            (p, text)
        })
        .collect()
}

/// A document split into prose lines and fenced code blocks.
struct Parts {
    /// (line number, text) of lines outside code blocks.
    prose: Vec<(usize, String)>,
    /// (line number of the fence, language, lines).
    blocks: Vec<(usize, String, Vec<String>)>,
}

fn parts(text: &str) -> Parts {
    let mut prose = Vec::new();
    let mut blocks = Vec::new();
    let mut open: Option<(usize, String, Vec<String>)> = None;
    for (i, line) in text.lines().enumerate() {
        let fence = line.trim_start().starts_with("```");
        match (&mut open, fence) {
            (None, true) => {
                let lang = line.trim_start().trim_start_matches('`').trim().to_owned();
                open = Some((i + 1, lang, Vec::new()));
            }
            (None, false) => prose.push((i + 1, line.to_owned())),
            (Some(_), true) => blocks.extend(open.take()),
            (Some((_, _, lines)), false) => lines.push(line.to_owned()),
        }
    }
    Parts { prose, blocks }
}

/// The `code` spans of a prose line.
fn spans(line: &str) -> Vec<String> {
    line.split('`')
        .enumerate()
        .filter(|(i, _)| i % 2 == 1)
        .map(|(_, s)| s.to_owned())
        .collect()
}

/// Every `--flag` in `text`.
fn flag_mentions(text: &str) -> Vec<String> {
    let b = text.as_bytes();
    let mut found = Vec::new();
    let mut i = 0;
    while i + 2 < b.len() {
        let boundary = i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'-');
        if boundary && b[i] == b'-' && b[i + 1] == b'-' && b[i + 2].is_ascii_lowercase() {
            let end = (i + 2..b.len())
                .find(|&j| !(b[j].is_ascii_lowercase() || b[j].is_ascii_digit() || b[j] == b'-'))
                .unwrap_or(b.len());
            found.push(text[i..end].trim_end_matches('-').to_owned());
            i = end;
        } else {
            i += 1;
        }
    }
    found
}

impl Cli {
    fn all_flags(&self) -> BTreeSet<&String> {
        self.tbac
            .values()
            .flatten()
            .chain(&self.tbacd)
            .chain(&self.sim)
            .collect()
    }

    /// Checks one command line (or a code span): if it runs one of the
    /// three binaries, its subcommand and flags; a bare `--flag` against
    /// every binary's. Other programs' lines are not looked at.
    fn check_command(&self, line: &str, problems: &mut Vec<String>, at: &str) {
        let line = line.split(" #").next().unwrap_or_default();
        let words: Vec<&str> = line.split_whitespace().collect();
        let Some(mut first) = words.first().copied() else {
            return;
        };
        if first.starts_with("--") {
            let all = self.all_flags();
            for f in flag_mentions(line) {
                if !all.contains(&f) {
                    problems.push(format!("{at}: {f}: no binary has this option"));
                }
            }
            return;
        }
        let mut rest = &words[1..];
        while first == "sudo" || (first.contains('=') && !first.starts_with('-')) {
            let Some((f, r)) = rest.split_first() else {
                return;
            };
            (first, rest) = (f, r);
        }
        let program = first.rsplit('/').next().unwrap_or(first);
        let (bin, args) = match program {
            "tbac" | "tbacd" | "tbac-sim" => (program, rest),
            "cargo" if rest.first() == Some(&"run") => {
                let bin = rest
                    .windows(2)
                    .find(|w| w[0] == "--bin")
                    .map_or("tbac", |w| w[1]);
                let Some(dashes) = rest.iter().position(|w| *w == "--") else {
                    return;
                };
                (bin, &rest[dashes + 1..])
            }
            _ => return,
        };
        let args = args.join(" ");
        let known: BTreeSet<String> = match bin {
            "tbacd" => self.tbacd.clone(),
            "tbac-sim" => self.sim.clone(),
            _ => {
                let top = &self.tbac[""];
                match args.split_whitespace().next() {
                    Some(sub) if sub.chars().all(|c| c.is_ascii_lowercase()) => {
                        match self.tbac.get(sub) {
                            Some(f) => f.union(top).cloned().collect(),
                            None => {
                                problems.push(format!("{at}: `tbac {sub}`: no such subcommand"));
                                return;
                            }
                        }
                    }
                    _ => top.clone(),
                }
            }
        };
        for f in flag_mentions(&args) {
            if !known.contains(&f) {
                problems.push(format!("{at}: `{bin}` has no option {f}"));
            }
        }
    }
}

/// Joins a shell block's continued lines (a trailing `\`, or an indented
/// line after a command) into command lines, comments dropped.
fn command_lines(lines: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut continued = false;
    for line in lines {
        let indented = line.starts_with(' ') || line.starts_with('\t');
        let text = line.trim();
        if text.starts_with('#') {
            continued = false;
            continue;
        }
        let body = text.trim_end_matches('\\').to_owned();
        match out.last_mut() {
            Some(last) if continued || (indented && !last.is_empty()) => {
                last.push(' ');
                last.push_str(&body);
            }
            _ => out.push(body),
        }
        continued = text.ends_with('\\');
    }
    out
}

/// The top-level keys a struct accepts, from serde's "expected one of".
fn top_keys<T: serde::de::DeserializeOwned>() -> BTreeSet<String> {
    let mut probe = toml::Table::new();
    probe.insert("__probe".to_owned(), toml::Value::Integer(0));
    let Err(e) = toml::Value::Table(probe).try_into::<T>() else {
        panic!("a probe key was accepted");
    };
    let e = e.to_string();
    let list = e.split("expected one of").nth(1).unwrap_or_default();
    list.split('`')
        .enumerate()
        .filter(|(i, _)| i % 2 == 1)
        .map(|(_, s)| s.to_owned())
        .collect()
}

/// Whether `path` (tables, then a key or a table) is a key that `T`
/// accepts: each segment tried as a table and as an array of tables.
fn accepts<T: serde::de::DeserializeOwned>(path: &[String]) -> bool {
    (0..1u32 << path.len()).any(|arrays| {
        let mut value = toml::Value::Integer(0);
        for (i, seg) in path.iter().enumerate().rev() {
            if arrays & (1 << i) != 0 {
                value = toml::Value::Array(vec![value]);
            }
            let mut t = toml::Table::new();
            t.insert(seg.clone(), value);
            value = toml::Value::Table(t);
        }
        match value.try_into::<T>() {
            Ok(_) => true,
            Err(e) => {
                // Accepted when serde got down to the key itself (a wrong
                // type there), or past it (a missing sibling): a struct
                // also reads a sequence positionally, so a type error
                // higher up is the wrong probe, not a known key.
                let e = e.to_string();
                let at = e
                    .rsplit_once("in `")
                    .map_or("", |(_, a)| a.trim_end().trim_end_matches('`'));
                let full = path.join(".");
                let parent = path[..path.len() - 1].join(".");
                !e.contains("unknown field")
                    && (at == full || (at == parent && e.starts_with("missing field")))
            }
        }
    })
}

/// Accepted by the daemon's configuration or by a scenario file.
fn known_key(path: &[String]) -> bool {
    accepts::<RawDaemon>(path) || accepts::<RawScenario>(path)
}

/// Every key path of a TOML document.
fn key_paths(prefix: &[String], table: &toml::Table, out: &mut Vec<Vec<String>>) {
    for (k, v) in table {
        let mut path = prefix.to_vec();
        path.push(k.clone());
        match v {
            toml::Value::Table(t) if !t.is_empty() => key_paths(&path, t, out),
            toml::Value::Array(a) if a.iter().all(toml::Value::is_table) && !a.is_empty() => {
                for t in a.iter().filter_map(toml::Value::as_table) {
                    key_paths(&path, t, out);
                }
            }
            _ => out.push(path),
        }
    }
}

const FILE_EXTENSIONS: [&str; 14] = [
    "csv", "toml", "rs", "md", "dbc", "png", "svg", "py", "sh", "json", "state", "lock", "service",
    "network",
];

fn is_ident(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// The key paths a code span names: `table.key`, `table.key = value`,
/// `[table]`, `[table] key`, `[table] key = "…" other = "…"`; only where
/// the first segment is a table of the configuration or a scenario.
fn span_keys(span: &str, tables: &BTreeSet<String>) -> Vec<Vec<String>> {
    let span = span.trim();
    let split = |p: &str| -> Option<Vec<String>> {
        let segs: Vec<String> = p.split('.').map(str::to_owned).collect();
        (segs.iter().all(|s| is_ident(s)) && tables.contains(&segs[0])).then_some(segs)
    };
    if let Some(rest) = span.strip_prefix('[') {
        let rest = rest.trim_start_matches('[');
        let Some((path, after)) = rest.split_once(']') else {
            return Vec::new();
        };
        let Some(path) = split(path) else {
            return Vec::new();
        };
        let after = after.trim_start_matches(']').trim();
        if after.is_empty() {
            return vec![path];
        }
        let words: Vec<&str> = after.split_whitespace().collect();
        let keys: Vec<&str> = if words.contains(&"=") {
            words
                .windows(2)
                .filter(|w| w[1] == "=")
                .map(|w| w[0])
                .collect()
        } else {
            words.into_iter().take(1).collect()
        };
        return keys
            .into_iter()
            .filter(|k| is_ident(k))
            .map(|k| {
                let mut p = path.clone();
                p.push(k.to_owned());
                p
            })
            .collect();
    }
    let head = span.split([' ', '=']).next().unwrap_or_default();
    if !head.contains('.') {
        return Vec::new();
    }
    let last = head.rsplit('.').next().unwrap_or_default();
    if FILE_EXTENSIONS.contains(&last) {
        return Vec::new();
    }
    split(head).into_iter().collect()
}

/// Paths ignored by git (made by runs, not in a clone): named, not kept.
fn ignored() -> Vec<String> {
    std::fs::read_to_string(Path::new(ROOT).join(".gitignore"))
        .unwrap_or_default()
        .lines()
        .map(|l| l.trim().trim_matches('/').to_owned())
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect()
}

/// Every repository path a text names.
fn path_mentions(text: &str) -> Vec<String> {
    const ROOTS: [&str; 7] = [
        "config/", "docs/", "tests/", "src/", "systemd/", "benches/", ".ci/",
    ];
    let mut found = Vec::new();
    for (i, _) in text.char_indices() {
        let before = text[..i].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || "/._-~$".contains(c)) {
            continue;
        }
        if let Some(root) = ROOTS.iter().find(|r| text[i..].starts_with(**r)) {
            let end = text[i..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || "_./-@".contains(c)))
                .map_or(text.len(), |n| i + n);
            let path = text[i..end].trim_end_matches(['.', ',', ':']);
            if path.len() > root.len() || path == "docs/" {
                found.push(path.to_owned());
            }
        }
    }
    found
}

/// GitHub's anchors of a markdown file's headings.
fn anchors(text: &str) -> BTreeSet<String> {
    parts(text)
        .prose
        .iter()
        .filter(|(_, l)| l.starts_with('#'))
        .map(|(_, l)| {
            l.trim_start_matches('#')
                .trim()
                .to_lowercase()
                .chars()
                .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
                .map(|c| if c == ' ' { '-' } else { c })
                .collect()
        })
        .collect()
}

/// The targets of a prose line's markdown links and images.
fn links(line: &str) -> Vec<String> {
    line.split("](")
        .skip(1)
        .filter_map(|s| s.split_once(')').map(|(t, _)| t.to_owned()))
        .collect()
}

#[test]
fn the_docs_name_only_what_exists() {
    let cli = cli();
    let tables: BTreeSet<String> = top_keys::<RawDaemon>()
        .into_iter()
        .chain(top_keys::<RawScenario>())
        .collect();
    assert!(
        tables.contains("realtime") && tables.contains("sensor_fault"),
        "{tables:?}"
    );
    let ignored = ignored();
    let root = Path::new(ROOT);
    let mut problems = Vec::new();
    let mut checked = (0, 0, 0, 0);
    for (doc, text) in documents() {
        let Parts { prose, blocks } = parts(&text);
        let at = |line: usize| format!("{}:{line}", doc.display());
        // Paths, anywhere.
        for (n, line) in text.lines().enumerate() {
            for path in path_mentions(line) {
                checked.0 += 1;
                let kept = ignored
                    .iter()
                    .any(|i| path.trim_end_matches('/').starts_with(i));
                if !kept && !root.join(&path).exists() {
                    problems.push(format!("{}: {path}: no such file", at(n + 1)));
                }
            }
        }
        for (n, line) in &prose {
            // Links and their anchors.
            for target in links(line) {
                if target.contains("://") || target.starts_with("mailto:") {
                    continue;
                }
                let (file, anchor) = target.split_once('#').unwrap_or((&target, ""));
                let file = if file.is_empty() {
                    root.join(&doc)
                } else {
                    root.join(doc.parent().unwrap_or(Path::new(""))).join(file)
                };
                checked.1 += 1;
                if !file.exists() {
                    problems.push(format!("{}: link {target}: no such file", at(*n)));
                } else if !anchor.is_empty() {
                    let text = std::fs::read_to_string(&file).unwrap_or_default();
                    if !anchors(&text).contains(anchor) {
                        problems.push(format!("{}: link {target}: no such heading", at(*n)));
                    }
                }
            }
            for span in spans(line) {
                cli.check_command(&span, &mut problems, &at(*n));
                checked.2 += 1;
                for key in span_keys(&span, &tables) {
                    checked.3 += 1;
                    if !known_key(&key) {
                        problems.push(format!(
                            "{}: `{span}`: {} is not a key",
                            at(*n),
                            key.join(".")
                        ));
                    }
                }
            }
        }
        for (n, lang, lines) in &blocks {
            match lang.as_str() {
                "sh" | "bash" | "shell" | "console" | "" => {
                    for line in command_lines(lines) {
                        checked.2 += 1;
                        cli.check_command(&line, &mut problems, &at(*n));
                    }
                }
                "toml" => match toml::from_str::<toml::Table>(&lines.join("\n")) {
                    Ok(table) => {
                        let mut paths = Vec::new();
                        key_paths(&[], &table, &mut paths);
                        for key in paths {
                            checked.3 += 1;
                            if !known_key(&key) {
                                problems.push(format!(
                                    "{}: {} is not a key",
                                    at(*n),
                                    key.join(".")
                                ));
                            }
                        }
                    }
                    Err(e) => problems.push(format!("{}: not TOML: {e}", at(*n))),
                },
                _ => {}
            }
        }
    }
    eprintln!(
        "checked {} paths, {} links, {} commands and spans, {} keys",
        checked.0, checked.1, checked.2, checked.3
    );
    assert!(
        checked.0 > 50 && checked.1 > 20 && checked.3 > 50,
        "{checked:?}"
    );
    assert!(
        problems.is_empty(),
        "stale statements:\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_checker_sees_what_is_stale() {
    let cli = cli();
    let mut problems = Vec::new();
    cli.check_command("tbac sim --config A --csv B --plot C", &mut problems, "ok");
    cli.check_command(
        "cargo run --release -- demo --iface vcan0",
        &mut problems,
        "ok",
    );
    cli.check_command(
        "target/release/tbacd --config config/vcan.toml",
        &mut problems,
        "ok",
    );
    cli.check_command(
        "tbac-sim --mode lockstep [--timeout-s 5]",
        &mut problems,
        "ok",
    );
    cli.check_command("candump --whatever vcan0", &mut problems, "ok");
    assert_eq!(problems, Vec::<String>::new());
    cli.check_command("tbac simulate --config A", &mut problems, "bad");
    cli.check_command("tbac step --plot X", &mut problems, "bad");
    cli.check_command("tbacd --dryrun", &mut problems, "bad");
    cli.check_command("--no-such-flag FILE", &mut problems, "bad");
    assert_eq!(problems.len(), 4, "{problems:?}");

    let tables: BTreeSet<String> = top_keys::<RawDaemon>()
        .into_iter()
        .chain(top_keys::<RawScenario>())
        .collect();
    for good in [
        "realtime.require_rt",
        "[frames.encoder] message = \"…\" position = \"…\"",
        "[drive] profile",
        "drive.watchdog_s",
        "joint.controller.kp",
        "[[sensor_fault]]",
    ] {
        let keys = span_keys(good, &tables);
        assert!(
            !keys.is_empty() && keys.iter().all(|k| known_key(k)),
            "{good}: {keys:?}"
        );
    }
    for bad in [
        "realtime.period",
        "[frames] idoffset",
        "safety.torque_maximum",
    ] {
        let keys = span_keys(bad, &tables);
        assert!(keys.iter().any(|k| !known_key(k)), "{bad}: {keys:?}");
    }
    assert!(span_keys("telemetry.csv", &tables).is_empty());
    assert_eq!(
        path_mentions("see config/vcan.toml, docs/hil.md. and /etc/tbac/x"),
        ["config/vcan.toml", "docs/hil.md"]
    );
}
