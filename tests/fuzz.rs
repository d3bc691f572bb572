//! `expo fuzz` on a short budget: no input panics, and the inputs reach past the first checks
//! (some are accepted, many distinct checks refuse the rest). `expo fuzz --iterations 1000000`
//! is the long run.

use crate::fixture;
use fuzz::{run_target, Target};

#[test]
fn no_fuzzed_input_panics_and_inputs_reach_every_layer_of_checks() {
    let d = fixture::tempdir();
    let real = fixture::shared().join("data");
    let seeds = vec![
        real.join("borealhdr_sample/cam0.txt"),
        real.join("borealhdr_sample/pcalib.txt"),
        real.join("crf/flir_bfs_g_func.yaml"),
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/demo.toml"),
    ];
    for target in Target::ALL {
        let r = run_target(target, 20_000, 7, &seeds, d.path()).unwrap();
        let refused: u64 = r.refused.values().sum();
        assert_eq!(r.panics, 0, "{target:?}: inputs that panicked: {:?}", r.findings);
        assert_eq!(r.accepted + refused, 20_000, "{target:?}");
        // A fuzzer stuck at the magic bytes would be refused by one or two checks only (the
        // g_func parser has four: YAML, count, finite, increasing).
        assert!(r.accepted > 20, "{target:?}: only {} inputs accepted", r.accepted);
        assert!(r.refused.len() >= 3, "{target:?}: refused by only {:?}", r.refused);
        eprintln!("{target:?}: {} accepted, refused by {:?}", r.accepted, r.refused);
    }
}
