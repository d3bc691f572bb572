//! Our cross-checked Hamming matcher against OpenCV's own `BFMatcher(NORM_HAMMING, crossCheck)`
//! on real ORB descriptors of rendered frames, with exact ties forced in.

use crate::fixture;
use opencv::core::{no_array, DMatch, Mat, Vector};
use opencv::prelude::*;
use sim::env::{Augment, Env, EnvConfig};
use vision::features::{Descriptor, Features, Match, Matcher, Orb};

fn to_mat(d: &[Descriptor]) -> Mat {
    let bytes: Vec<u8> = d.iter().flat_map(|w| w.iter().flat_map(|x| x.to_le_bytes())).collect();
    Mat::new_rows_cols_with_data(d.len() as i32, 32, &bytes).unwrap().try_clone().unwrap()
}

fn opencv_matches(q: &[Descriptor], t: &[Descriptor]) -> Vec<Match> {
    let m = opencv::features2d::BFMatcher::create(opencv::core::NORM_HAMMING, true).unwrap();
    let mut out: Vector<DMatch> = Vector::new();
    m.train_match(&to_mat(q), &to_mat(t), &mut out, &no_array()).unwrap();
    let mut v: Vec<Match> = out
        .iter()
        .map(|d| Match { query: d.query_idx as usize, train: d.train_idx as usize, distance: d.distance as u32 })
        .collect();
    v.sort_by_key(|m| m.query);
    v
}

#[test]
fn the_matcher_agrees_with_opencvs_cross_checked_bfmatcher_on_real_orb_descriptors_with_ties() {
    let data = fixture::data(fixture::hallway());
    let mut env = Env::new(data, EnvConfig { augment: Augment::none(), ..EnvConfig::default() }, 4).unwrap();
    env.reset().unwrap();
    let mut orb = Orb::new(500).unwrap();
    let mut frames = Vec::new();
    for _ in 0..4 {
        let mut f = Features::default();
        orb.detect(&env.frame_image().to_u8(), &mut f).unwrap();
        frames.push(f);
        env.step(0.0).unwrap();
    }
    let mut matcher = Matcher::default();
    let mut compared = 0;
    for pair in frames.windows(2) {
        let (q, mut t) = (pair[1].descriptors.clone(), pair[0].descriptors.clone());
        assert!(q.len() > 100 && t.len() > 100, "{} and {} descriptors", q.len(), t.len());
        // Ties: exact copies of some train descriptors (equal distances to every query), and a
        // query repeated (two queries with the same best train).
        let copies: Vec<Descriptor> = t.iter().step_by(7).copied().collect();
        t.extend(copies);
        let mut q = q;
        q.push(q[3]);
        let mut ours = Vec::new();
        matcher.match_cross_checked(&q, &t, &mut ours);
        ours.sort_by_key(|m| m.query);
        let theirs = opencv_matches(&q, &t);
        assert!(theirs.len() > 50, "{} OpenCV matches", theirs.len());
        assert_eq!(ours, theirs, "our cross-checked matches differ from OpenCV's");
        compared += theirs.len();
    }
    assert!(compared > 150);
}
