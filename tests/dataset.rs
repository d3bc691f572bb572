use crate::fixture;
use imaging::borealhdr::{import, ImportConfig};
use imaging::dataset::Sequence;
use imaging::{imageio, Image};
use opencv::core::{KeyPoint, Mat, Vector};
use opencv::prelude::*;
use scenes::synthetic::{generate, GeneratorConfig, SceneKind};

#[test]
fn real_sample_groups_into_nine_full_brackets() {
    let seq = Sequence::open(&fixture::boreal()).unwrap();
    assert_eq!(seq.len(), 9);
    assert_eq!(seq.layout.states.len(), 6);
    // The capture starts mid-bracket (no 1 ms frame) and stops one frame into the next one.
    assert_eq!((seq.layout.trimmed_start, seq.layout.trimmed_end), (5, 1));
    assert_eq!(seq.layout.brackets[0].rows[0].image_id, 5);
    let br = seq.load_bracket(8, Some((256, 192))).unwrap();
    assert_eq!(br.images.len(), 6);
    assert!(br.images.iter().all(|im| (im.width, im.height) == (256, 192)));
    // Longer exposures are brighter.
    let means: Vec<f64> = br.images.iter().map(|im| im.mean_normalised()).collect();
    assert!(means.windows(2).all(|w| w[1] > w[0]), "{means:?}");
    let native = seq.load_bracket(0, None).unwrap();
    assert_eq!((native.images[0].width, native.images[0].height), (480, 300));
}

fn orb_count(img: &Image<u8>) -> usize {
    let mat = Mat::new_rows_cols_with_data(img.height as i32, img.width as i32, &img.data).unwrap();
    let mut orb = opencv::features2d::ORB::create_def().unwrap();
    let mut kps = Vector::<KeyPoint>::new();
    orb.detect(&mat, &mut kps, &Mat::default()).unwrap();
    kps.len()
}

#[test]
fn every_scene_generates_a_valid_textured_hdr_sequence() {
    for scene in SceneKind::ALL {
        let dir = fixture::tempdir();
        let cfg = GeneratorConfig::new(scene, 6, 11);
        generate(&cfg, dir.path(), &|| {}).unwrap();
        let seq = Sequence::open(dir.path()).unwrap();
        assert_eq!(seq.len(), 6, "{scene:?}");
        let us: Vec<f64> = seq.layout.states.iter().map(|e| e.0).collect();
        assert_eq!(us, vec![50.0, 200.0, 1000.0, 5000.0, 20000.0]);
        assert_eq!(seq.expo_ref.as_ref().map(|r| r.len()), Some(6));
        let gt = imaging::trajectory::read_tum(&dir.path().join("groundtruth.txt")).unwrap();
        assert_eq!(gt.len(), 6);
        assert!((gt[5].pose.translation.vector - gt[0].pose.translation.vector).norm() > 1.0, "the camera moves");
        let report = launch::dataset::check(dir.path()).unwrap();
        assert!(report.problems.is_empty(), "{scene:?}: {:?}", report.problems);
        // At the reference exposure, a frame is well exposed and full of ORB features.
        let lut = imaging::Response::from_g_func_yaml(&dir.path().join("crf.yaml")).unwrap().lut();
        for b in [0, 5] {
            let br = seq.load_bracket(b, None).unwrap();
            let target = seq.expo_ref.as_ref().unwrap()[b];
            let k = imaging::synth::choose_seed(&br.exposures, target);
            let img = imaging::synth::synthesize(&lut, &br.images[k], br.exposures[k], target);
            let m = img.mean_normalised();
            assert!((m - 0.5).abs() < 0.08, "{scene:?} bracket {b}: mean {m} at expo_ref");
            let n = orb_count(&img.to_u8());
            assert!(n >= 150, "{scene:?} bracket {b}: only {n} ORB features");
        }
        // 12-bit data in the top bits, as BorealHDR stores it.
        let raw = imageio::read_u16(&seq.image_path(&seq.layout.brackets[0].rows[2]).unwrap()).unwrap();
        assert!(raw.data.iter().all(|v| v % 16 == 0));
    }
}

#[test]
fn generation_is_deterministic_from_the_seed() {
    let (a, b, c) = (fixture::tempdir(), fixture::tempdir(), fixture::tempdir());
    for (d, seed) in [(&a, 5), (&b, 5), (&c, 6)] {
        generate(&GeneratorConfig::new(SceneKind::Courtyard, 3, seed), d.path(), &|| {}).unwrap();
    }
    let read = |d: &tempfile::TempDir, n: &str| std::fs::read(d.path().join(n)).unwrap();
    for name in ["cam0.txt", "groundtruth.txt", "expo_ref.txt", "cam0/00000007.png"] {
        assert_eq!(read(&a, name), read(&b, name), "{name} differs between two runs with one seed");
    }
    assert_ne!(read(&a, "cam0/00000007.png"), read(&c, "cam0/00000007.png"), "the seed changes the noise");
}

#[test]
fn generate_if_stale_keeps_a_current_sequence_and_remakes_a_stale_one() {
    // A sequence made before a scene changed must not be judged as today's scene: the demo and
    // the training script regenerate with --if-stale, which trusts only generator.txt.
    let d = fixture::tempdir();
    let args = |seed: u64| launch::dataset::GenerateArgs {
        scene: "hallway".into(),
        brackets: 2,
        seed,
        out: d.path().to_path_buf(),
        size: (64, 48),
        crf: None,
        if_stale: true,
    };
    let stamp = || std::fs::metadata(d.path().join("cam0/00000003.png")).unwrap().modified().unwrap();
    launch::dataset::generate(&args(1)).unwrap();
    let text = std::fs::read_to_string(d.path().join("generator.txt")).unwrap();
    assert!(text.contains("scene hallway, seed 1, 64x48, 2 brackets"), "{text}");
    let first = stamp();
    std::thread::sleep(std::time::Duration::from_millis(20));
    launch::dataset::generate(&args(1)).unwrap();
    assert_eq!(stamp(), first, "an up-to-date sequence was regenerated");
    // Another seed, or a generator.txt from an older scene version, is stale.
    launch::dataset::generate(&args(2)).unwrap();
    let second = stamp();
    assert_ne!(second, first, "a sequence with another seed was kept");
    std::thread::sleep(std::time::Duration::from_millis(20));
    let old = std::fs::read_to_string(d.path().join("generator.txt")).unwrap().replacen(
        &format!("generator {}:", scenes::synthetic::GENERATOR_VERSION),
        "generator 1:",
        1,
    );
    std::fs::write(d.path().join("generator.txt"), old).unwrap();
    launch::dataset::generate(&args(2)).unwrap();
    assert_ne!(stamp(), second, "a sequence from an older scene version was kept");
}

#[test]
fn the_switch_scene_turns_the_lights_off_and_on() {
    let dir = fixture::tempdir();
    generate(&GeneratorConfig::new(SceneKind::Switch, 20, 1), dir.path(), &|| {}).unwrap();
    let refs = Sequence::open(dir.path()).unwrap().expo_ref.unwrap();
    let (on, off, on_again) = (refs[2].0, refs[10].0, refs[17].0);
    assert!(off > 5.0 * on && off > 5.0 * on_again, "reference exposures {on} / {off} / {on_again}");
}

#[test]
fn corridor_and_parking_spend_half_their_path_far_darker_than_the_other_half() {
    // What makes exposure decide on them (docs/judge.md, "The table"): no held exposure serves both
    // halves. The corridor's lamp-lit first half and parking's hall have a mid-grey exposure over
    // 5 EV above the sunlit alley's and yard's (6.5 measured on both at 512x384), and the bright
    // part holds the whole second half of the path.
    for scene in [SceneKind::Corridor, SceneKind::Parking] {
        let dir = fixture::tempdir();
        generate(&GeneratorConfig::new(scene, 20, 1), dir.path(), &|| {}).unwrap();
        let refs: Vec<f64> = Sequence::open(dir.path()).unwrap().expo_ref.unwrap().iter().map(|e| e.0).collect();
        let dark = refs[..5].iter().cloned().fold(f64::INFINITY, f64::min);
        let bright = refs[10..].iter().cloned().fold(0.0, f64::max);
        let name = scene.name();
        assert!(dark > 32.0 * bright, "{name}: {dark} µs against {bright} µs: under 5 EV apart ({refs:?})");
        let bright_min = refs[10..].iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(bright < 2.0 * bright_min, "{name}: the second half is not all bright: {refs:?}");
    }
}

/// Writes a BorealHDR-style folder from the real grey sample: each grey pixel becomes a 2x2
/// Bayer cell of 12-bit values, in `<ms>/<ns>.png`.
fn boreal_layout(root: &std::path::Path) -> Vec<Image<u16>> {
    let seq = Sequence::scan(&fixture::boreal()).unwrap();
    let mut originals = Vec::new();
    for b in &seq.layout.brackets[..2] {
        for r in &b.rows {
            let grey = imageio::read_u16(&seq.image_path(r).unwrap()).unwrap();
            let (w, h) = (grey.width, grey.height);
            let mut raw = Image::<u16>::new(2 * w, 2 * h);
            for y in 0..2 * h {
                for x in 0..2 * w {
                    raw.data[y * 2 * w + x] = grey.get(x / 2, y / 2) >> 4;
                }
            }
            let dir = root.join("camera_left").join(format!("{}", r.expo_t_us / 1000.0));
            std::fs::create_dir_all(&dir).unwrap();
            let ns = (r.timestamp * 1e9) as u64;
            imageio::write(&dir.join(format!("{ns}.png")), &raw).unwrap();
            originals.push(grey);
        }
    }
    originals
}

#[test]
fn borealhdr_import_restores_the_grey_sequence() {
    let (src, out) = (fixture::tempdir(), fixture::tempdir());
    let originals = boreal_layout(src.path());
    std::fs::write(src.path().join("camera_left/notes.txt"), "not an exposure").unwrap();
    let cfg = ImportConfig { camera: "camera_left".into(), bin: 2, pcalib: Some(fixture::boreal().join("pcalib.txt")) };
    let s = import(src.path(), out.path(), &cfg, &|| {}).unwrap();
    assert_eq!(s.images, 12);
    assert_eq!((s.width, s.height), (480, 300));
    assert_eq!(s.exposures_ms, vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0]);
    assert_eq!(s.skipped.len(), 1, "{:?}", s.skipped);
    let seq = Sequence::open(out.path()).unwrap();
    assert_eq!(seq.len(), 2);
    assert!(seq.response_path().is_some(), "pcalib copied");
    let first = seq.load_bracket(0, None).unwrap();
    assert_eq!(first.images[0].data, originals[0].data, "12-bit values back in the top bits");
    assert_eq!(first.exposures[5].0, 32000.0);
}
