use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// `../shared` beside the workspace (as laid out for sessions and CI), or `$EXPO_SHARED`.
pub fn shared() -> PathBuf {
    let p = std::env::var_os("EXPO_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    assert!(p.join("data").is_dir(), "shared data not found at {} (set EXPO_SHARED)", p.display());
    p
}

pub fn boreal() -> PathBuf {
    shared().join("data/borealhdr_sample")
}

pub fn paper_crf() -> PathBuf {
    shared().join("data/crf/flir_bfs_g_func.yaml")
}

pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

/// A small synthetic hallway sequence (12 brackets: the gentle lamp-lit corridor, its light
/// changing only toward the window at its end), generated once per test run.
pub fn hallway() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempdir();
        let cfg = scenes::synthetic::GeneratorConfig::new(scenes::synthetic::SceneKind::Hallway, 12, 3);
        scenes::synthetic::generate(&cfg, d.path(), &|| {}).expect("generate hallway");
        d
    })
    .path()
}

/// Copies a sequence folder (cam0.txt, cam0/, side files) so a test can break it.
pub fn copy_seq(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst.join("cam0")).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
        }
    }
    for entry in std::fs::read_dir(src.join("cam0")).unwrap() {
        let p = entry.unwrap().path();
        std::fs::copy(&p, dst.join("cam0").join(p.file_name().unwrap())).unwrap();
    }
}

/// Runs an `expo` command line in-process, as the binary would.
pub fn expo(args: &[&str]) -> anyhow::Result<()> {
    use clap::Parser;
    let mut argv = vec!["expo"];
    argv.extend_from_slice(args);
    launch::run(launch::Cli::try_parse_from(argv)?)
}

/// A generated sequence of `scene` with `brackets` brackets, made once per test run and shared.
pub fn scene(name: &'static str, brackets: usize) -> &'static Path {
    scene_part(name, brackets, brackets)
}

/// The first `brackets` brackets of `scene` paced as a sequence of `path` brackets (a short
/// sequence that moves per frame as the demo's long ones do), made once per test run.
pub fn scene_part(name: &'static str, brackets: usize, path: usize) -> &'static Path {
    scene_seeded(name, brackets, path, 1)
}

/// As `scene_part`, from generator seed `seed` (1 is the agents' training seed; 2 gives the
/// dev versions the older tables of docs/judge.md judged, other textures on the same geometry).
pub fn scene_seeded(name: &'static str, brackets: usize, path: usize, seed: u64) -> &'static Path {
    use std::collections::HashMap;
    use std::sync::Mutex;
    type Key = (&'static str, usize, usize, u64);
    static DIRS: OnceLock<Mutex<HashMap<Key, &'static tempfile::TempDir>>> = OnceLock::new();
    let mut dirs = DIRS.get_or_init(Default::default).lock().unwrap();
    let d = dirs.entry((name, brackets, path, seed)).or_insert_with(|| {
        let d = Box::leak(Box::new(tempdir()));
        let kind = scenes::synthetic::SceneKind::parse(name).unwrap();
        let mut cfg = scenes::synthetic::GeneratorConfig::new(kind, brackets, seed);
        cfg.path_brackets = Some(path);
        scenes::synthetic::generate(&cfg, d.path(), &|| {}).expect("generate scene");
        d
    });
    d.path()
}

/// A loaded sequence for environments and evaluation.
pub fn data(dir: &Path) -> std::sync::Arc<sim::env::SequenceData> {
    std::sync::Arc::new(sim::env::SequenceData::load(dir, (256, 192), None).expect("load sequence"))
}

/// The text of `configs/zenoh/EXAMPLE` with its certificate files taken from `tls` and its own
/// certificate (the name its file name starts with: `robot` for robot-mtls.json5) swapped for
/// `cert`'s. Only the file paths move; endpoints such as `"tls/0.0.0.0:7448"` stay.
pub fn zenoh_example(example: &str, tls: &Path, cert: &str) -> String {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(repo.join("configs/zenoh").join(example)).unwrap();
    let own = example.split('-').next().unwrap();
    let text = text.replace(&format!("tls/{own}."), &format!("tls/{cert}."));
    ["ca.pem".to_string(), format!("{cert}.")]
        .iter()
        .fold(text, |t, f| t.replace(&format!("\"tls/{f}"), &format!("\"{}/{f}", tls.display())))
}

/// Says that a check did not run, where the log of a passing test run shows it: straight to
/// the process's stderr (`eprintln!` in a passing test is captured and never shown).
pub fn shout(what: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "\n!!! NOT CHECKED: {what}\n");
}

/// The Python of the independent checkers (PyPI's eclipse-zenoh, rosbags, mcap), set by
/// scripts/setup.sh in .cargo/config.toml.
pub fn ros_python() -> String {
    std::env::var("EXPO_ROS_PYTHON")
        .ok()
        .or_else(|| option_env!("EXPO_ROS_PYTHON").map(String::from))
        .expect("EXPO_ROS_PYTHON is set by scripts/setup.sh (.cargo/config.toml)")
}
