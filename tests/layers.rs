//! The layers Cargo enforces (ARCHITECTURE.md, "Crates as layers"), read from `cargo tree`:
//! one crate depends on Zenoh, the core crates have neither libtorch nor Zenoh, the wire depends
//! on serde and bincode alone, `expo` (and its bench) uses no node crate, and the robot's camera
//! node builds without libtorch and without what only `launch` and the trainers use.

use std::collections::BTreeSet;
use std::process::Command;

/// `cargo tree` over the workspace, normal dependencies, one crate per line.
fn tree(args: &[&str]) -> Vec<String> {
    tree_lines(args).iter().map(|l| l.split(' ').next().unwrap_or("").to_string()).collect()
}

/// `cargo tree`'s lines as it prints them.
fn tree_lines(args: &[&str]) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let root = workspace();
    let out = Command::new(cargo)
        .current_dir(&root)
        .args(["tree", "--offline", "-e", "normal", "--prefix", "none"])
        .args(args)
        .output()
        .expect("running cargo tree");
    assert!(out.status.success(), "cargo tree {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(str::to_string).collect()
}

const OURS: [&str; 22] = [
    "wire",
    "ros",
    "imaging",
    "vision",
    "sim",
    "policy",
    "settings",
    "agent",
    "bus",
    "collect",
    "node",
    "scenes",
    "evaluation",
    "actor_node",
    "learner_node",
    "camera_node",
    "launcher",
    "bench",
    "launch",
    "fuzz",
    "monitor",
    "tests",
];

#[test]
fn exactly_one_workspace_crate_depends_on_zenoh() {
    let direct: BTreeSet<String> = tree(&["-i", "zenoh", "--depth", "1"]).into_iter().skip(1).collect();
    assert_eq!(direct, BTreeSet::from(["bus".to_string()]), "crates that name zenoh");
}

/// The transport is transport only: no OpenCV, no libtorch, none of the imaging or policy
/// code, so a tool that only moves messages builds in a fraction of the time.
#[test]
fn the_bus_builds_without_opencv_libtorch_or_the_imaging_core() {
    let deps = tree(&["-p", "bus"]);
    for banned in ["opencv", "tch", "torch-sys", "imaging", "policy", "settings", "agent"] {
        assert!(!deps.iter().any(|d| d == banned), "bus depends on {banned}");
    }
    assert!(deps.iter().any(|d| d == "zenoh") && deps.iter().any(|d| d == "wire"), "{deps:?}");
}

#[test]
fn the_core_crates_have_neither_libtorch_nor_zenoh() {
    for c in ["wire", "ros", "imaging", "vision", "sim", "policy", "settings"] {
        let deps = tree(&["-p", c]);
        for banned in ["tch", "torch-sys", "zenoh"] {
            assert!(!deps.iter().any(|d| d == banned), "{c} depends on {banned}");
        }
    }
    // The network's shape is a setting: settings sits below the policy runtime, not above it.
    assert!(!tree(&["-p", "settings"]).iter().any(|d| d == "policy"), "settings depends on policy");
    let wire: BTreeSet<String> = tree(&["-p", "wire", "--depth", "1"]).into_iter().skip(1).collect();
    assert_eq!(wire, BTreeSet::from(["bincode".to_string(), "serde".to_string()]), "the wire's dependencies");
    // The agent may use libtorch, never the network; nor may the judging above it. The worlds
    // need neither.
    for c in ["agent", "evaluation", "scenes"] {
        assert!(!tree(&["-p", c]).iter().any(|d| d == "zenoh"), "{c} depends on zenoh");
    }
    for c in ["scenes", "fuzz", "monitor"] {
        assert!(!tree(&["-p", c]).iter().any(|d| d == "tch" || d == "torch-sys"), "{c} depends on libtorch");
    }
    for c in OURS {
        assert!(!tree(&["-p", c]).iter().any(|d| d == "common"), "{c} still depends on the old `common`");
    }
}

#[test]
fn the_command_line_tool_and_its_bench_depend_on_no_node_crate() {
    // The launcher starts the nodes' binaries; it never links their crates.
    for c in ["launch", "launcher", "bench"] {
        let deps = tree(&["-p", c]);
        for node in ["actor_node", "learner_node", "camera_node"] {
            assert!(!deps.iter().any(|d| d == node), "{c} depends on {node}");
        }
    }
}

/// The upload path is the robot's: no libtorch, no simulator or VO, no launch tool, and the
/// network only through the bus; the robot's camera node builds it.
#[test]
fn the_upload_path_builds_for_the_robot_and_talks_only_through_the_bus() {
    let deps = tree(&["-p", "collect"]);
    for banned in ["tch", "torch-sys", "vision", "sim", "agent", "launch", "node"] {
        assert!(!deps.iter().any(|d| d == banned), "collect depends on {banned}");
    }
    assert!(deps.iter().any(|d| d == "bus"), "{deps:?}");
    let lean = tree(&["-p", "camera_node", "--no-default-features"]);
    assert!(lean.iter().any(|d| d == "collect"), "the robot's camera node collects and uploads");
}

#[test]
fn the_camera_node_builds_without_libtorch_when_asked() {
    let lean = tree(&["-p", "camera_node", "--no-default-features"]);
    assert!(!lean.iter().any(|d| d == "torch-sys" || d == "tch"), "the lean camera node pulls libtorch");
    assert!(lean.iter().any(|d| d == "policy"), "it runs policies through the policy runtime");
    let full = tree(&["-p", "camera_node"]);
    assert!(full.iter().any(|d| d == "torch-sys"), "the default build keeps the exact path");
}

/// The robot's build compiles what a camera needs and nothing only the trainers and `expo`
/// use: no features, geometry or VO (`vision`), no environment, rewards or evaluation (`sim`),
/// no synthetic scenes or calibration (`scenes`), and OpenCV without its feature and geometry
/// modules.
#[test]
fn the_robot_build_compiles_none_of_what_only_launch_and_the_trainers_use() {
    let lean = tree(&["-p", "camera_node", "--no-default-features"]);
    for banned in
        ["vision", "sim", "scenes", "evaluation", "agent", "launcher", "bench", "launch", "actor_node", "learner_node"]
    {
        assert!(!lean.iter().any(|d| d == banned), "the robot's camera node builds {banned}");
    }
    let opencv =
        tree_lines(&["-p", "camera_node", "--no-default-features", "-i", "opencv", "--depth", "0", "-f", "{p} [{f}]"]);
    let line = opencv.first().expect("opencv in the robot's build");
    assert!(line.contains("imgcodecs") && line.contains("imgproc"), "{line}");
    assert!(
        !line.contains("features2d") && !line.contains("calib3d"),
        "the robot builds OpenCV's feature modules: {line}"
    );
    // Where the launch-only modules live (the crates above, which the robot does not build).
    let root = workspace();
    for (m, home) in [
        ("synthetic", "common/scenes"),
        ("calibrate", "common/scenes"),
        ("validate", "common/scenes"),
        ("eval", "common/sim"),
        ("env", "common/sim"),
        ("reward", "common/sim"),
        ("vo", "common/vision"),
        ("features", "common/vision"),
    ] {
        assert!(root.join(home).join("src").join(format!("{m}.rs")).is_file(), "{m} in {home}");
        assert!(!root.join("common/imaging/src").join(format!("{m}.rs")).exists(), "{m} back in imaging");
    }
    // The full build has them all.
    let full = tree(&["-p", "launch"]);
    assert!(["vision", "sim", "scenes", "imaging"].iter().all(|c| full.iter().any(|d| d == c)), "{full:?}");
}

/// Our library and binary crates, as folders of the workspace.
const CRATE_DIRS: [&str; 21] = [
    "common/wire",
    "common/ros",
    "common/imaging",
    "common/vision",
    "common/policy",
    "common/settings",
    "common/sim",
    "common/agent",
    "common/bus",
    "common/collect",
    "common/node",
    "common/scenes",
    "common/evaluation",
    "actor_node",
    "learner_node",
    "camera_node",
    "launcher",
    "bench",
    "launch",
    "fuzz",
    "monitor",
];

fn workspace() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Every `.rs` file under `root` but build scripts and anything in a `target` folder.
fn rs_files(root: &std::path::Path) -> Vec<std::path::PathBuf> {
    let (mut out, mut stack) = (Vec::new(), vec![root.to_path_buf()]);
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() && !p.ends_with("target") {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") && !p.ends_with("build.rs") {
                out.push(p);
            }
        }
    }
    out
}

/// A source file without its line comments (docs name modules freely) and without its unit
/// tests (a test may reach anywhere in its crate).
fn code_of(path: &std::path::Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => &text[..],
    };
    text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// Identifiers that follow `prefix` in `code` (`crate::` → `eval`, `verdict`, ...).
fn after(code: &str, prefix: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = code;
    while let Some(i) = rest.find(prefix) {
        let before = rest[..i].chars().next_back();
        rest = &rest[i + prefix.len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
            continue;
        }
        let id: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if !id.is_empty() {
            out.insert(id);
        }
    }
    out
}

/// ARCHITECTURE.md, "no module cycles": within a crate, following `crate::` paths (and, from
/// the crate root, `module::` paths) never comes back to where it started. An item of the root
/// (`lib.rs`) used from a module is an arrow to the root, so helpers that every module uses
/// live in a module of their own, below them.
#[test]
fn no_module_of_a_crate_reaches_back_to_itself() {
    let mut circles = Vec::new();
    for dir in CRATE_DIRS {
        let src = workspace().join(dir).join("src");
        let mut files = std::collections::BTreeMap::new();
        for e in std::fs::read_dir(&src).unwrap().flatten() {
            let p = e.path();
            let name = p.file_stem().unwrap().to_string_lossy().to_string();
            if p.extension().is_some_and(|x| x == "rs") {
                files.insert(name, p);
            } else if p.join("mod.rs").is_file() {
                files.insert(name, p.join("mod.rs"));
            }
        }
        let root = if files.contains_key("lib") { "lib" } else { "main" };
        let mut edges: std::collections::BTreeMap<String, BTreeSet<String>> = Default::default();
        for (name, path) in &files {
            let code = code_of(path);
            let mut to: BTreeSet<String> = after(&code, "crate::")
                .into_iter()
                .map(|m| if files.contains_key(&m) { m } else { root.to_string() })
                .collect();
            if name == root {
                for m in files.keys().filter(|m| *m != root) {
                    if after(&code, &format!("{m}::")).iter().next().is_some() {
                        to.insert(m.clone());
                    }
                }
            }
            to.remove(name);
            edges.insert(name.clone(), to);
        }
        // A path from each module back to itself, depth first.
        for start in edges.keys() {
            let mut stack = vec![(start.clone(), vec![start.clone()])];
            let mut seen = BTreeSet::new();
            while let Some((at, path)) = stack.pop() {
                for next in &edges[&at] {
                    if next == start {
                        circles.push(format!("{dir}: {} -> {start}", path.join(" -> ")));
                    } else if seen.insert(next.clone()) {
                        let mut p = path.clone();
                        p.push(next.clone());
                        stack.push((next.clone(), p));
                    }
                }
            }
        }
    }
    assert!(circles.is_empty(), "module circles:\n{}", circles.join("\n"));
}

/// Every dependency a crate lists is named in its code: no crate compiles (or makes the robot
/// compile) a library it does not use. `cargo machete` does the same from crates.io; this check
/// needs no install. Build-dependencies are the build script's and not read here.
#[test]
fn no_crate_lists_a_dependency_its_code_never_names() {
    let mut unused = Vec::new();
    for dir in CRATE_DIRS.iter().chain(&["tests"]) {
        let root = workspace().join(dir);
        let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
        let code: String = rs_files(&root).iter().map(|p| std::fs::read_to_string(p).unwrap()).collect();
        let mut section = String::new();
        for line in manifest.lines() {
            let l = line.trim();
            if let Some(s) = l.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
                section = s.to_string();
                continue;
            }
            if section != "dependencies" && section != "dev-dependencies" {
                continue;
            }
            let Some(name) = l.split(['.', '=', ' ']).next().filter(|n| !n.is_empty() && !n.starts_with('#')) else {
                continue;
            };
            let id = name.replace('-', "_");
            let used = [format!("{id}::"), format!("{id}!"), format!("use {id};"), format!("extern crate {id}")]
                .iter()
                .any(|p| names_at_a_path_start(&code, p));
            if !used {
                unused.push(format!("{dir} [{section}] {name}"));
            }
        }
    }
    assert!(unused.is_empty(), "listed but never named in the code:\n{}", unused.join("\n"));
}

/// ARCHITECTURE.md, "Must hold": the same, by an independent tool: cargo-machete (installed by
/// scripts/setup.sh, which names it in .cargo/config.toml as `EXPO_MACHETE`) finds no dependency
/// a crate of the workspace lists and never uses.
#[test]
fn cargo_machete_finds_no_unused_dependency() {
    let bin = std::env::var("EXPO_MACHETE").expect(
        "EXPO_MACHETE is not set: run scripts/setup.sh (it installs cargo-machete and names it in .cargo/config.toml)",
    );
    let out = std::process::Command::new(&bin)
        .arg(workspace())
        .output()
        .unwrap_or_else(|e| panic!("running {bin}: {e} (scripts/setup.sh installs it)"));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && !text.contains("found the following unused"), "cargo-machete:\n{text}");
}

/// Whether `code` has `pattern` where a path starts (`bench::`, `::bench::`): not inside a
/// longer name or a path (`agent::policy::Policy` does not name the `policy` crate).
fn names_at_a_path_start(code: &str, pattern: &str) -> bool {
    code.match_indices(pattern).any(|(i, _)| {
        let before = code[..i].strip_suffix("::").unwrap_or(&code[..i]).chars().next_back();
        !before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
    })
}

/// The lines of `fn <name>` in `file` (from its signature to its closing brace in column 0).
fn fn_lines(file: &str, name: &str) -> usize {
    let text = std::fs::read_to_string(workspace().join(file)).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let start = lines
        .iter()
        .position(|l| l.starts_with(&format!("pub fn {name}(")) || l.starts_with(&format!("fn {name}(")))
        .unwrap_or_else(|| panic!("no fn {name} in {file}"));
    let end = lines[start..].iter().position(|l| *l == "}").unwrap_or_else(|| panic!("fn {name} in {file} never ends"));
    end + 1
}

/// ARCHITECTURE.md, "Must hold": the camera node's and the actor's `run_on` compose parts named
/// elsewhere and stay under 80 lines; a stage or a sink that grows goes into its own function,
/// not into the loop.
#[test]
fn the_node_loops_stay_under_80_lines() {
    for file in ["camera_node/src/lib.rs", "actor_node/src/lib.rs"] {
        let n = fn_lines(file, "run_on");
        assert!(n < 80, "{file}: run_on is {n} lines");
    }
}

/// ARCHITECTURE.md, "Must hold": the library crates under the nodes each have their own error
/// type (or share the core's), never anyhow's: anyhow is for the binaries, the CLI and the
/// crates that only they call. `node` names anyhow for `node_main` alone (the binaries' entry);
/// `evaluation` still uses it throughout (issue 38, left).
#[test]
fn the_library_crates_use_their_own_errors_not_anyhow() {
    // Every crate under common/ but node (checked below).
    let libraries = CRATE_DIRS.iter().filter(|d| d.starts_with("common/") && **d != "common/node");
    let mut users = Vec::new();
    for dir in libraries {
        let manifest = std::fs::read_to_string(workspace().join(dir).join("Cargo.toml")).unwrap();
        if manifest.lines().any(|l| l.trim_start().starts_with("anyhow")) {
            users.push(dir);
        }
    }
    assert!(users.is_empty(), "library crates on anyhow: {users:?}");
    let node = std::fs::read_to_string(workspace().join("common/node/src/lib.rs")).unwrap();
    let (before, from_main) = node.split_once("pub fn node_main").expect("node_main in common/node/src/lib.rs");
    let after_main = from_main.split_once("\n}\n").map_or("", |(_, rest)| rest);
    assert!(!before.contains("anyhow") && !after_main.contains("anyhow"), "common/node names anyhow outside node_main");
    for f in std::fs::read_dir(workspace().join("common/node/src")).unwrap().flatten() {
        let text = std::fs::read_to_string(f.path()).unwrap();
        assert!(f.file_name() == "lib.rs" || !text.contains("anyhow"), "{:?} names anyhow", f.path());
    }
}

/// ARCHITECTURE.md, "Must hold": no crate re-exports another crate's error as its own (a crate
/// either has its error type or names the one it uses where it uses it).
#[test]
fn no_crate_re_exports_another_crates_error() {
    let mut found = Vec::new();
    for dir in CRATE_DIRS {
        for p in rs_files(&workspace().join(dir).join("src")) {
            for l in std::fs::read_to_string(&p).unwrap().lines() {
                let Some(path) = l.trim().strip_prefix("pub use ") else { continue };
                let local = ["crate::", "self::", "super::"].iter().any(|s| path.starts_with(s))
                    || !path.contains("::")
                    || std::fs::metadata(p.with_file_name(format!("{}.rs", path.split("::").next().unwrap()))).is_ok();
                if !local && path.contains("Error") {
                    found.push(format!("{}: {}", p.display(), l.trim()));
                }
            }
        }
    }
    assert!(found.is_empty(), "another crate's error re-exported:\n{}", found.join("\n"));
}
