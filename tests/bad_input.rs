use crate::fixture;
use imaging::dataset::Sequence;
use imaging::{imageio, Image, Response};
use std::path::Path;

fn broken_copy() -> tempfile::TempDir {
    let d = fixture::tempdir();
    fixture::copy_seq(&fixture::boreal(), d.path());
    d
}

fn edit_cam0(dir: &Path, f: impl FnOnce(&mut Vec<String>)) {
    let p = dir.join("cam0.txt");
    let mut lines: Vec<String> = std::fs::read_to_string(&p).unwrap().lines().map(String::from).collect();
    f(&mut lines);
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
}

#[test]
fn a_missing_image_names_the_file_and_the_cam0_line() {
    let d = broken_copy();
    std::fs::remove_file(d.path().join("cam0/00000010.png")).unwrap();
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("cam0/00000010.tif|png") && e.contains("cam0.txt:11"), "{e}");
    // The CLI says the same and fails, without a panic.
    let e = fixture::expo(&["crf", "validate", "--seq", d.path().to_str().unwrap()]).unwrap_err();
    assert!(format!("{e:#}").contains("00000010"), "{e:#}");
}

#[test]
fn an_8_bit_image_is_refused_by_name() {
    let d = broken_copy();
    let p = d.path().join("cam0/00000012.png");
    let img16 = imageio::read_u16(&p).unwrap();
    imageio::write(&p, &img16.to_u8()).unwrap();
    let seq = Sequence::open(d.path()).unwrap();
    let e = seq.load_bracket(1, None).unwrap_err().to_string();
    assert!(e.contains("00000012.png") && e.contains("expected a 16-bit 1-channel image, got 8-bit 1-channel"), "{e}");
    let report = launch::dataset::check(d.path()).unwrap();
    assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
    assert!(report.problems[0].contains("00000012.png"));
}

#[test]
fn an_undecodable_image_is_refused_by_name() {
    let d = broken_copy();
    std::fs::write(d.path().join("cam0/00000020.png"), b"not a png at all").unwrap();
    let seq = Sequence::open(d.path()).unwrap();
    let e = seq.load_bracket(2, None).unwrap_err().to_string();
    assert!(e.contains("00000020.png") && e.contains("cannot decode"), "{e}");
}

#[test]
fn a_malformed_row_names_line_and_field() {
    let d = broken_copy();
    edit_cam0(d.path(), |l| l[6] = "6 1695668703.5 abc 0".into());
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.ends_with("cam0.txt:7: expo_t_us `abc` is not a number"), "{e}");
    edit_cam0(d.path(), |l| l[6] = "6 1695668703.5 1000".into());
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("cam0.txt:7: expected 4 fields"), "{e}");
    edit_cam0(d.path(), |l| l[6] = "6 1695668703.5 -1000 0".into());
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("cam0.txt:7: expo_t_us -1000 must be positive"), "{e}");
}

#[test]
fn a_bracket_missing_an_exposure_names_its_line() {
    let d = broken_copy();
    // Bracket 2 (cam0.txt lines 18..23) loses its 4 ms frame (line 20).
    edit_cam0(d.path(), |l| {
        l.remove(19);
    });
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("cam0.txt:18: bracket 2 lacks exposure state(s) 4000"), "{e}");
    let report = launch::dataset::check(d.path()).unwrap();
    assert_eq!(report.brackets, 8, "the other brackets still count");
    assert!(report.problems.iter().any(|p| p.contains("bracket 2 lacks")));
}

#[test]
fn expo_ref_must_have_one_value_per_bracket() {
    let d = broken_copy();
    std::fs::write(d.path().join("expo_ref.txt"), "4000\n4000\n").unwrap();
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("expo_ref.txt: 2 values for 9 full brackets"), "{e}");
    std::fs::write(d.path().join("expo_ref.txt"), "4000\nfast\n").unwrap();
    let e = Sequence::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("expo_ref.txt:2: `fast` is not a number"), "{e}");
}

#[test]
fn a_non_monotone_response_is_refused_with_its_index() {
    let d = fixture::tempdir();
    let mut g: Vec<f64> = Response::from_g_func_yaml(&fixture::paper_crf()).unwrap().samples().to_vec();
    g[100] = g[99] - 0.01;
    let p = d.path().join("bad.yaml");
    std::fs::write(&p, format!("g_func: {g:?}\n")).unwrap();
    let e = Response::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.yaml") && e.contains("not strictly increasing at sample 100"), "{e}");

    std::fs::write(&p, "g_func: [1.0, 2.0, 3.0]\n").unwrap();
    let e = Response::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("field `g_func`: expected 256 values, got 3"), "{e}");
    std::fs::write(&p, "g_func: [1.0, 2.0\n").unwrap();
    let e = Response::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bad.yaml: field `g_func`"), "{e}");

    let pc = d.path().join("pcalib.txt");
    let mut vals: Vec<String> = (1..=256).map(|v| v.to_string()).collect();
    vals[40] = "30".into();
    std::fs::write(&pc, vals.join(" ")).unwrap();
    let e = Response::from_file(&pc).unwrap_err().to_string();
    assert!(e.contains("pcalib.txt") && e.contains("sample 40"), "{e}");
    std::fs::write(&pc, "1 2 x\n").unwrap();
    let e = Response::from_file(&pc).unwrap_err().to_string();
    assert!(e.contains("pcalib.txt:1: value 2 `x` is not a number"), "{e}");
}

#[test]
fn images_of_different_sizes_in_one_bracket_are_refused() {
    let d = broken_copy();
    imageio::write(&d.path().join("cam0/00000007.png"), &Image::<u16>::new(64, 48)).unwrap();
    let e = Sequence::open(d.path()).unwrap().load_bracket(0, None).unwrap_err().to_string();
    assert!(e.contains("00000007.png") && e.contains("64x48"), "{e}");
}
