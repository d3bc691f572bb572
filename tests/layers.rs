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
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    let out = Command::new(cargo)
        .current_dir(&root)
        .args(["tree", "--offline", "-e", "normal", "--prefix", "none"])
        .args(args)
        .output()
        .expect("running cargo tree");
    assert!(out.status.success(), "cargo tree {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(str::to_string).collect()
}

const OURS: [&str; 16] = [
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
    "actor_node",
    "learner_node",
    "camera_node",
    "launch",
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
    let wire: BTreeSet<String> = tree(&["-p", "wire", "--depth", "1"]).into_iter().skip(1).collect();
    assert_eq!(wire, BTreeSet::from(["bincode".to_string(), "serde".to_string()]), "the wire's dependencies");
    // The agent may use libtorch, never the network.
    assert!(!tree(&["-p", "agent"]).iter().any(|d| d == "zenoh"));
    for c in OURS {
        assert!(!tree(&["-p", c]).iter().any(|d| d == "common"), "{c} still depends on the old `common`");
    }
}

#[test]
fn the_command_line_tool_and_its_bench_depend_on_no_node_crate() {
    let deps = tree(&["-p", "launch"]);
    for node in ["actor_node", "learner_node", "camera_node"] {
        assert!(!deps.iter().any(|d| d == node), "launch depends on {node}");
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
/// no synthetic scenes or calibration (`launch`), and OpenCV without its feature and geometry
/// modules.
#[test]
fn the_robot_build_compiles_none_of_what_only_launch_and_the_trainers_use() {
    let lean = tree(&["-p", "camera_node", "--no-default-features"]);
    for banned in ["vision", "sim", "agent", "launch", "actor_node", "learner_node"] {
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
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    for (m, home) in [
        ("synthetic", "launch"),
        ("calibrate", "launch"),
        ("validate", "launch"),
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
    assert!(["vision", "sim", "imaging"].iter().all(|c| full.iter().any(|d| d == c)), "{full:?}");
}
