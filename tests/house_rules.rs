//! The house rules of ARCHITECTURE.md, checked on the source itself: the layering of the
//! top-level modules, no cycles between modules, no I/O in physics and tasks, no MAVLink
//! message built and no axis flipped in the daemon outside the mapping and `frames.rs`, no
//! panicking shortcut on the flight path, no function over 100 lines outside tests (but the ones
//! ARCHITECTURE.md names, with why), and every file opening with the comment that says what it
//! is for.
//!
//! The source is read as text by a small lexer: comments and the insides of string and char
//! literals are blanked (so a `crate::` in a doc link or a `{` in a string counts for nothing),
//! then every item under `#[cfg(test)]` is cut out (tests may use anything). What is left is
//! the program; its `crate::...` and `super::...` paths are its dependencies.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers of ARCHITECTURE.md "Layering", lowest first. A module may use modules of its own
/// layer and lower ones (and the crate root's items); a cycle inside a layer is caught by
/// [`no_two_modules_use_each_other_round_a_cycle`].
const LAYERS: &[&[&str]] = &[
    &["cpu", "config", "flightlog"],
    &["physics"],
    &["frames", "tasks"],
    &["control", "link"],
    &["policy"],
    &["trace", "training_log", "train", "sim"],
    &["plot"],
    &["eval"],
    &["operator"],
    &["fly"],
    &["sitl"],
    &["program"],
    &["scenario", "fuzz", "sweep"],
];

/// One source file of `src/` as the rules see it.
struct Source {
    path: PathBuf,
    /// The module the file is (`fly::pilot`; empty for the crate root).
    module: Vec<String>,
    /// The text with comments and literals blanked and `#[cfg(test)]` items cut out (lines
    /// kept, so line numbers stay true).
    program: String,
    /// The text as written.
    text: String,
}

fn sources() -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    walk(&root, &mut files);
    files.sort();
    let mut out = Vec::new();
    for path in files {
        let rel = path.strip_prefix(&root).unwrap().to_path_buf();
        if rel == Path::new("main.rs") {
            continue; // the binary: above everything, parses and dispatches
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let mut module: Vec<String> = rel
            .with_extension("")
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        if matches!(module.last().map(String::as_str), Some("mod" | "lib")) {
            module.pop();
        }
        let program = cut_test_items(&blank_comments_and_literals(&text));
        out.push(Source {
            path: rel,
            module,
            program,
            text,
        });
    }
    out
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            walk(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Comments become spaces, string and char literals keep their quotes with blank insides;
/// newlines stay.
fn blank_comments_and_literals(src: &str) -> String {
    let c: Vec<char> = src.chars().collect();
    let mut out = String::with_capacity(src.len());
    let blank = |ch: char| if ch == '\n' { '\n' } else { ' ' };
    let mut i = 0;
    while i < c.len() {
        let next = c.get(i + 1).copied();
        if c[i] == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                out.push(' ');
                i += 1;
            }
        } else if c[i] == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    out.push_str("  ");
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    out.push_str("  ");
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(blank(c[i]));
                    i += 1;
                }
            }
        } else if let Some(hashes) = raw_string_start(&c, i) {
            // r"..." / r#"..."# / br"...": up to the quote followed by as many hashes.
            let open = c[i..].iter().position(|&x| x == '"').unwrap() + i;
            for _ in i..=open {
                out.push(' ');
            }
            i = open + 1;
            while i < c.len() {
                if c[i] == '"' && (0..hashes).all(|k| c.get(i + 1 + k) == Some(&'#')) {
                    for _ in 0..=hashes {
                        out.push(' ');
                    }
                    i += 1 + hashes;
                    break;
                }
                out.push(blank(c[i]));
                i += 1;
            }
        } else if c[i] == '"' {
            out.push('"');
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' {
                    out.push(' ');
                    i += 1;
                }
                if i < c.len() {
                    out.push(blank(c[i]));
                    i += 1;
                }
            }
            out.push('"');
            i += 1;
        } else if c[i] == '\'' && is_char_literal(&c, i) {
            out.push('\'');
            i += 1;
            while i < c.len() && c[i] != '\'' {
                if c[i] == '\\' {
                    out.push(' ');
                    i += 1;
                }
                out.push(' ');
                i += 1;
            }
            out.push('\'');
            i += 1;
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out
}

/// At `i` a raw string starts (`r"`, `r#`, `br"`, `br#`, not inside an identifier): its hash count.
fn raw_string_start(c: &[char], i: usize) -> Option<usize> {
    if i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_') {
        return None;
    }
    let mut j = i;
    if c.get(j) == Some(&'b') {
        j += 1;
    }
    if c.get(j) != Some(&'r') {
        return None;
    }
    j += 1;
    let mut hashes = 0;
    while c.get(j) == Some(&'#') {
        hashes += 1;
        j += 1;
    }
    (c.get(j) == Some(&'"')).then_some(hashes)
}

/// A `'` that opens a char literal (`'a'`, `'\n'`), not a lifetime (`'a`).
fn is_char_literal(c: &[char], i: usize) -> bool {
    match c.get(i + 1) {
        Some('\\') => true,
        Some(_) => c.get(i + 2) == Some(&'\''),
        None => false,
    }
}

/// From `from`, where the item there ends: at its `;` when one comes before any `{` (false: no
/// body), else at the `}` that closes the first `{` (true); the text's last index if it ends
/// first.
fn item_end(c: &[char], from: usize) -> (usize, bool) {
    let mut depth = 0usize;
    for (k, &ch) in c.iter().enumerate().skip(from) {
        match ch {
            ';' if depth == 0 => return (k, false),
            '{' => depth += 1,
            '}' if depth > 0 => {
                depth -= 1;
                if depth == 0 {
                    return (k, true);
                }
            }
            _ => {}
        }
    }
    (c.len().saturating_sub(1), depth > 0)
}

/// Cut every item under `#[cfg(test)]` (to its `;` or its closing brace), keeping newlines.
fn cut_test_items(src: &str) -> String {
    let mut s: Vec<char> = src.chars().collect();
    let pat: Vec<char> = "#[cfg(test)]".chars().collect();
    let mut i = 0;
    while i + pat.len() <= s.len() {
        if s[i..i + pat.len()] != pat[..] {
            i += 1;
            continue;
        }
        let (j, _) = item_end(&s, i + pat.len());
        let end = (j + 1).min(s.len());
        for ch in &mut s[i..end] {
            if *ch != '\n' {
                *ch = ' ';
            }
        }
        i = j + 1;
    }
    s.into_iter().collect()
}

fn is_ident(ch: char) -> bool {
    ch.is_alphanumeric() || ch == '_'
}

/// The paths this source names from the crate: `crate::a::b`, `crate::{a::b, c}` and
/// `super::x` resolved against the file's module.
fn crate_paths(src: &Source) -> Vec<Vec<String>> {
    let c: Vec<char> = src.program.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < c.len() {
        let starts_word = i == 0 || !(is_ident(c[i - 1]) || c[i - 1] == ':');
        if starts_word && c[i..].starts_with(&['c', 'r', 'a', 't', 'e', ':', ':']) {
            let mut j = i + 7;
            read_group_or_path(&c, &mut j, Vec::new(), &mut out);
            i = j;
        } else if starts_word && c[i..].starts_with(&['s', 'u', 'p', 'e', 'r', ':', ':']) {
            let mut base = src.module.clone();
            let mut j = i;
            while c[j..].starts_with(&['s', 'u', 'p', 'e', 'r', ':', ':']) {
                base.pop();
                j += 7;
            }
            read_group_or_path(&c, &mut j, base, &mut out);
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

/// Read `a::b::c`, or `{x, y::z}` (nested), after a `::`, pushing each full path.
fn read_group_or_path(c: &[char], j: &mut usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) {
    let mut path = prefix;
    loop {
        while *j < c.len() && c[*j].is_whitespace() {
            *j += 1;
        }
        if c.get(*j) == Some(&'{') {
            *j += 1;
            loop {
                while *j < c.len() && (c[*j].is_whitespace() || c[*j] == ',') {
                    *j += 1;
                }
                if *j >= c.len() || c[*j] == '}' {
                    *j += 1;
                    return;
                }
                let before = *j;
                read_group_or_path(c, j, path.clone(), out);
                // skip `as name` and anything else up to the next entry
                while *j < c.len() && c[*j] != ',' && c[*j] != '}' {
                    *j += 1;
                }
                if *j == before {
                    *j += 1;
                }
            }
        }
        let start = *j;
        while *j < c.len() && is_ident(c[*j]) {
            *j += 1;
        }
        if *j == start {
            out.push(path);
            return;
        }
        path.push(c[start..*j].iter().collect());
        if c.get(*j) == Some(&':') && c.get(*j + 1) == Some(&':') {
            *j += 2;
        } else {
            out.push(path);
            return;
        }
    }
}

/// module -> the modules it uses (the longest prefix of each path that is a module file).
fn dependency_graph(sources: &[Source]) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let modules: BTreeSet<Vec<String>> = sources.iter().map(|s| s.module.clone()).collect();
    let mut graph = BTreeMap::new();
    for s in sources {
        let deps: &mut BTreeSet<Vec<String>> = graph.entry(s.module.clone()).or_default();
        for path in crate_paths(s) {
            let target = (0..=path.len())
                .rev()
                .map(|n| path[..n].to_vec())
                .find(|p| modules.contains(p))
                .unwrap_or_default();
            deps.insert(target);
        }
    }
    graph
}

fn nested(a: &[String], b: &[String]) -> bool {
    a.starts_with(b) || b.starts_with(a)
}

fn layer_of(top: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&top))
}

#[test]
fn every_top_level_module_has_a_layer_and_uses_no_higher_one() {
    let sources = sources();
    let mut problems = Vec::new();
    for s in &sources {
        if let Some(top) = s.module.first() {
            if layer_of(top).is_none() {
                problems.push(format!(
                    "src/{}: module `{top}` is in no layer of ARCHITECTURE.md",
                    s.path.display()
                ));
            }
        }
    }
    for (from, deps) in dependency_graph(&sources) {
        let (Some(a), true) = (from.first(), true) else {
            continue;
        };
        for to in deps {
            let Some(b) = to.first() else { continue };
            if a == b {
                continue;
            }
            if let (Some(la), Some(lb)) = (layer_of(a), layer_of(b)) {
                if lb > la {
                    problems.push(format!(
                        "{} (layer {la}) uses {} (layer {lb}): a module may use only its own \
                         layer and lower ones",
                        from.join("::"),
                        to.join("::")
                    ));
                }
            }
        }
    }
    assert!(problems.is_empty(), "layering:\n{}", problems.join("\n"));
}

#[test]
fn no_two_modules_use_each_other_round_a_cycle() {
    let graph = dependency_graph(&sources());
    // Edges between a module and its own ancestors or descendants are the module tree, not
    // a use of another module: a child may use its parent's items.
    let edges: BTreeMap<&Vec<String>, Vec<&Vec<String>>> = graph
        .iter()
        .map(|(a, deps)| (a, deps.iter().filter(|b| !nested(a, b)).collect()))
        .collect();
    // Tarjan's strongly connected components.
    struct Walk<'a> {
        edges: &'a BTreeMap<&'a Vec<String>, Vec<&'a Vec<String>>>,
        index: BTreeMap<&'a Vec<String>, usize>,
        low: BTreeMap<&'a Vec<String>, usize>,
        stack: Vec<&'a Vec<String>>,
        cycles: Vec<Vec<String>>,
    }
    fn visit<'a>(w: &mut Walk<'a>, v: &'a Vec<String>) {
        let n = w.index.len();
        w.index.insert(v, n);
        w.low.insert(v, n);
        w.stack.push(v);
        for &u in w.edges.get(v).map(|e| e.as_slice()).unwrap_or(&[]) {
            if !w.index.contains_key(u) {
                visit(w, u);
                let lu = w.low[u];
                let lv = w.low.get_mut(v).unwrap();
                *lv = (*lv).min(lu);
            } else if w.stack.contains(&u) {
                let iu = w.index[u];
                let lv = w.low.get_mut(v).unwrap();
                *lv = (*lv).min(iu);
            }
        }
        if w.low[v] == w.index[v] {
            let mut component = Vec::new();
            while let Some(u) = w.stack.pop() {
                component.push(u.join("::"));
                if u == v {
                    break;
                }
            }
            if component.len() > 1 {
                component.sort();
                w.cycles.push(component);
            }
        }
    }
    let mut w = Walk {
        edges: &edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        cycles: Vec::new(),
    };
    for v in edges.keys() {
        if !w.index.contains_key(*v) {
            visit(&mut w, v);
        }
    }
    let described: Vec<String> = w.cycles.iter().map(|c| c.join(" <-> ")).collect();
    assert!(
        described.is_empty(),
        "module cycles (each set uses itself round a loop):\n{}",
        described.join("\n")
    );
}

#[test]
fn physics_and_tasks_do_no_io_of_their_own() {
    // Their config files are read through `config::load`, the mechanism; nothing else.
    let io = [
        "std::fs",
        "std::net",
        "std::process",
        "std::io::",
        "tokio",
        "println!",
        "eprintln!",
        "print!",
        "File::",
    ];
    let mut problems = Vec::new();
    for s in sources() {
        if !matches!(
            s.module.first().map(String::as_str),
            Some("physics" | "tasks")
        ) {
            continue;
        }
        for (n, line) in s.program.lines().enumerate() {
            for what in io {
                if line.contains(what) {
                    problems.push(format!("src/{}:{}: {what}", s.path.display(), n + 1));
                }
            }
        }
    }
    assert!(
        problems.is_empty(),
        "I/O in physics or tasks:\n{}",
        problems.join("\n")
    );
}

/// Every `fn` item of the program with its first line and length in lines.
fn functions(s: &Source) -> Vec<(String, usize, usize)> {
    let lines: Vec<&str> = s.program.lines().collect();
    let c: Vec<char> = s.program.chars().collect();
    let mut line_of = Vec::with_capacity(c.len());
    let mut line = 1;
    for &ch in &c {
        line_of.push(line);
        if ch == '\n' {
            line += 1;
        }
    }
    let _ = lines;
    let mut out = Vec::new();
    let mut i = 0;
    while i + 3 < c.len() {
        let word_start = i == 0 || !is_ident(c[i - 1]);
        if !(word_start && c[i] == 'f' && c[i + 1] == 'n' && c[i + 2].is_whitespace()) {
            i += 1;
            continue;
        }
        let mut j = i + 2;
        while j < c.len() && c[j].is_whitespace() {
            j += 1;
        }
        let name_start = j;
        while j < c.len() && is_ident(c[j]) {
            j += 1;
        }
        if j == name_start {
            i += 1;
            continue;
        }
        let name: String = c[name_start..j].iter().collect();
        let (end, has_body) = item_end(&c, j);
        if !has_body {
            i = j;
            continue;
        }
        let first = line_of[i];
        let last = line_of[end.min(c.len() - 1)];
        out.push((name, first, last - first + 1));
        i = j;
    }
    out
}

/// Every line of the program in the sources under `prefix` (a module path), with its file and
/// number.
fn program_lines(prefixes: &[&[&str]]) -> Vec<(String, usize, String)> {
    let mut out = Vec::new();
    for s in sources() {
        let inside = prefixes.iter().any(|p| {
            p.iter()
                .enumerate()
                .all(|(i, seg)| s.module.get(i).map(String::as_str) == Some(*seg))
        });
        if !inside {
            continue;
        }
        for (n, line) in s.program.lines().enumerate() {
            out.push((format!("src/{}", s.path.display()), n + 1, line.to_string()));
        }
    }
    out
}

#[test]
fn the_daemon_builds_no_mavlink_message_itself() {
    // A message is built by a struct literal of the `mavlink` crate's `X_DATA` type; in `fly`
    // only the mapping (`link/mavlink/`) may write one. A return type `-> X_DATA {` is not one.
    let mut problems = Vec::new();
    for (file, n, line) in program_lines(&[&["fly"]]) {
        let mut rest = line.as_str();
        while let Some(at) = rest.find("_DATA") {
            let after = rest[at + 5..].trim_start();
            let before = rest[..at].trim_end_matches(|c: char| {
                c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_'
            });
            if after.starts_with('{') && !before.trim_end().ends_with("->") {
                problems.push(format!("{file}:{n}: {}", line.trim()));
            }
            rest = &rest[at + 5..];
        }
    }
    assert!(
        problems.is_empty(),
        "MAVLink messages built outside link/mavlink/:\n{}",
        problems.join("\n")
    );
}

#[test]
fn no_axis_is_flipped_outside_frames() {
    // ENU/FLU <-> NED/FRD negates y and z: a unary minus on a `.y`, `.z`, `[1]` or `[2]` in the
    // daemon or the MAVLink mapping would be a conversion written outside src/frames.rs.
    let mut problems = Vec::new();
    for (file, n, line) in program_lines(&[&["fly"], &["link", "mavlink"]]) {
        let c: Vec<char> = line.chars().collect();
        for (i, &ch) in c.iter().enumerate() {
            if ch != '-' {
                continue;
            }
            let prev = c[..i].iter().rev().find(|x| !x.is_whitespace());
            let unary = matches!(
                prev,
                None | Some('(' | ',' | '=' | '[' | '{' | '*' | '+' | '/')
            ) && c.get(i + 1) != Some(&'>')
                && c.get(i + 1) != Some(&'=');
            if !unary {
                continue;
            }
            let operand: String = c[i + 1..]
                .iter()
                .skip_while(|x| x.is_whitespace())
                .take_while(|x| is_ident(**x) || matches!(x, '.' | '[' | ']'))
                .collect();
            let flips = [".y", ".z", "[1]", "[2]"]
                .iter()
                .any(|a| operand.ends_with(a));
            if flips {
                problems.push(format!("{file}:{n}: {}", line.trim()));
            }
        }
    }
    assert!(
        problems.is_empty(),
        "axis sign flips outside src/frames.rs:\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_flight_path_has_no_panicking_shortcuts() {
    // The modules a flight runs through: the daemon, the operator seam, the link, the
    // controllers, the policy, frames and the flight log. (Indexing is not checked here.)
    let modules: &[&[&str]] = &[
        &["fly"],
        &["operator"],
        &["link"],
        &["control"],
        &["policy"],
        &["frames"],
        &["flightlog"],
    ];
    let shortcuts = [
        ".unwrap()",
        ".expect(",
        "panic!",
        "unreachable!",
        "todo!",
        "unimplemented!",
    ];
    let mut problems = Vec::new();
    for (file, n, line) in program_lines(modules) {
        for what in shortcuts {
            if line.contains(what) {
                problems.push(format!("{file}:{n}: {what}"));
            }
        }
    }
    assert!(
        problems.is_empty(),
        "a flight could panic here:\n{}",
        problems.join("\n")
    );
}

#[test]
fn no_function_is_over_100_lines_but_those_architecture_names() {
    let architecture =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("ARCHITECTURE.md"))
            .unwrap();
    let mut problems = Vec::new();
    for s in sources() {
        for (name, line, len) in functions(&s) {
            let named = format!("`{}` `{name}`", s.path.display());
            if len > 100 && !architecture.contains(&named) {
                problems.push(format!(
                    "src/{}:{line}: fn {name} is {len} lines (ARCHITECTURE.md names no reason: \
                     write `src/{}` `{name}` there with one, or split it)",
                    s.path.display(),
                    s.path.display()
                ));
            }
        }
    }
    assert!(
        problems.is_empty(),
        "long functions:\n{}",
        problems.join("\n")
    );
}

#[test]
fn every_source_file_opens_with_what_it_is_for() {
    let mut problems = Vec::new();
    for s in sources() {
        if !s.text.trim_start().starts_with("//!") {
            problems.push(format!("src/{}", s.path.display()));
        }
    }
    assert!(
        problems.is_empty(),
        "files without an opening `//!` comment:\n{}",
        problems.join("\n")
    );
}

#[test]
fn the_lexer_sees_through_comments_strings_and_test_items() {
    let src =
        "//! x\nuse crate::a::b; // crate::c\nfn f() { let s = \"crate::d {\"; let c = '{'; }\n\
               /* crate::e */ fn g<'a>(x: &'a str) {}\n#[cfg(test)]\nmod tests { use crate::f; }\n\
               use crate::{g::h, i::{j, k::l}};\nfn m() { super::n::o(); }\n";
    let s = Source {
        path: "p/q.rs".into(),
        module: vec!["p".into(), "q".into()],
        program: cut_test_items(&blank_comments_and_literals(src)),
        text: src.into(),
    };
    let paths: Vec<String> = crate_paths(&s).iter().map(|p| p.join("::")).collect();
    assert_eq!(paths, ["a::b", "g::h", "i::j", "i::k::l", "p::n::o"]);
    let fns: Vec<(String, usize, usize)> = functions(&s);
    let names: Vec<&str> = fns.iter().map(|f| f.0.as_str()).collect();
    assert_eq!(names, ["f", "g", "m"]);
    assert_eq!(fns[0].1, 3);
}
