//! Image features for the feat and pose rewards and for visual odometry: OpenCV ORB detection,
//! our own cross-checked brute-force Hamming matcher, and OpenCV's RANSAC homography and
//! fundamental matrix (the track reward's verification).
//!
//! The matcher reproduces `cv::BFMatcher(NORM_HAMMING, crossCheck=true)` exactly (query i's best
//! train j, lowest index on ties, kept when j's best query is i; see the test against OpenCV) but
//! computes the whole distance table once with hardware popcount, where OpenCV's cross-check runs
//! the search twice.

use imaging::image::Image;
use imaging::{Error, Result};
use opencv::core::{KeyPoint, Mat, Point2f, Vector};
use opencv::prelude::*;

/// One 256-bit ORB descriptor as four words.
pub type Descriptor = [u64; 4];

/// Keypoint positions and descriptors of one frame.
#[derive(Clone, Debug, Default)]
pub struct Features {
    pub points: Vec<(f32, f32)>,
    pub descriptors: Vec<Descriptor>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// An ORB detector with OpenCV's defaults (500 features, 8 levels, scale 1.2, FAST 20).
pub struct Orb {
    orb: opencv::core::Ptr<opencv::features2d::ORB>,
    keypoints: Vector<KeyPoint>,
    descriptors: Mat,
}

impl Orb {
    pub fn new(n_features: usize) -> Result<Self> {
        Self::with_levels(n_features, 8)
    }

    /// The same detector over `levels` pyramid levels (fewer: finer keypoint positions).
    pub fn with_levels(n_features: usize, levels: usize) -> Result<Self> {
        let orb = opencv::features2d::ORB::create(
            n_features as i32,
            1.2,
            levels as i32,
            31,
            0,
            2,
            opencv::features2d::ORB_ScoreType::HARRIS_SCORE,
            31,
            20,
        )
        .map_err(Error::cv("ORB::create"))?;
        Ok(Orb { orb, keypoints: Vector::new(), descriptors: Mat::default() })
    }

    /// Detects and describes keypoints of an 8-bit image.
    pub fn detect(&mut self, img: &Image<u8>, out: &mut Features) -> Result<()> {
        imaging::image::with_mat(img, |m| {
            self.orb
                .detect_and_compute(m, &opencv::core::no_array(), &mut self.keypoints, &mut self.descriptors, false)
                .map_err(Error::cv("ORB detectAndCompute"))
        })?;
        out.points.clear();
        out.descriptors.clear();
        out.points.extend(self.keypoints.iter().map(|k| (k.pt().x, k.pt().y)));
        if !self.keypoints.is_empty() {
            let bytes = self.descriptors.data_bytes().map_err(Error::cv("descriptor bytes"))?;
            if bytes.len() != 32 * self.keypoints.len() {
                return Err(Error::invalid(
                    "ORB descriptors",
                    format!("{} bytes for {} keypoints", bytes.len(), self.keypoints.len()),
                ));
            }
            out.descriptors.extend(bytes.chunks_exact(32).map(|c| {
                let w = |k: usize| u64::from_le_bytes(c[8 * k..8 * k + 8].try_into().expect("8 bytes"));
                [w(0), w(1), w(2), w(3)]
            }));
        }
        Ok(())
    }
}

/// A match: query index, train index, Hamming distance.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Match {
    pub query: usize,
    pub train: usize,
    pub distance: u32,
}

/// Reusable buffers for [`match_cross_checked`].
#[derive(Default)]
pub struct Matcher {
    best_train: Vec<(u32, u32)>,
    best_query: Vec<(u32, u32)>,
}

#[inline(always)]
pub(crate) fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones() + (a[3] ^ b[3]).count_ones()
}

impl Matcher {
    /// Cross-checked brute-force Hamming matching, in query order.
    pub fn match_cross_checked(&mut self, query: &[Descriptor], train: &[Descriptor], out: &mut Vec<Match>) {
        out.clear();
        if query.is_empty() || train.is_empty() {
            return;
        }
        self.best_train.clear();
        self.best_train.resize(query.len(), (u32::MAX, 0));
        self.best_query.clear();
        self.best_query.resize(train.len(), (u32::MAX, 0));
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has POPCNT (checked just above).
            unsafe { self.table_popcnt(query, train) };
        } else {
            self.table(query, train);
        }
        #[cfg(not(target_arch = "x86_64"))]
        self.table(query, train);
        for (i, &(d, j)) in self.best_train.iter().enumerate() {
            if self.best_query[j as usize].1 as usize == i {
                out.push(Match { query: i, train: j as usize, distance: d });
            }
        }
    }

    #[inline(always)]
    fn table(&mut self, query: &[Descriptor], train: &[Descriptor]) {
        for (i, q) in query.iter().enumerate() {
            let mut best = (u32::MAX, 0u32);
            for (j, t) in train.iter().enumerate() {
                let d = hamming(q, t);
                if d < best.0 {
                    best = (d, j as u32);
                }
                // Queries are visited in order, so a strict `<` keeps the lowest index on ties.
                let bq = &mut self.best_query[j];
                if d < bq.0 {
                    *bq = (d, i as u32);
                }
            }
            self.best_train[i] = best;
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn table_popcnt(&mut self, query: &[Descriptor], train: &[Descriptor]) {
        self.table(query, train)
    }
}

/// Inliers of a RANSAC homography (OpenCV, 3 px, its default 2000 iterations / 0.995) mapping
/// the query points of `matches` onto their train points; below 5 matches, the match count
/// (as the reference does, no homography being defined).
pub fn homography_inliers(query: &Features, train: &Features, matches: &[Match], ransac_px: f64) -> Result<usize> {
    if matches.len() <= 4 {
        return Ok(matches.len());
    }
    let (src, dst) = matched_points(query, train, matches);
    let mut mask = Mat::default();
    let h = opencv::calib3d::find_homography(&src, &dst, &mut mask, opencv::calib3d::RANSAC, ransac_px)
        .map_err(Error::cv("findHomography"))?;
    if h.empty() || mask.empty() {
        return Ok(0);
    }
    Ok(mask.data_bytes().map_err(Error::cv("homography mask"))?.iter().filter(|&&m| m != 0).count())
}

/// Which of `matches` (query side the newer frame) a RANSAC fundamental matrix keeps (OpenCV
/// `FM_RANSAC`, `epipolar_px` from the epipolar line, confidence 0.99): `out[i]` for
/// `matches[i]`. Below 8 matches, or when no matrix is found, none is verified (a track cannot be
/// told from a coincidence). Returns how many were kept.
pub fn fundamental_inliers(
    query: &Features,
    train: &Features,
    matches: &[Match],
    epipolar_px: f64,
    out: &mut Vec<bool>,
) -> Result<usize> {
    out.clear();
    out.resize(matches.len(), false);
    if matches.len() < 8 {
        return Ok(0);
    }
    let (src, dst) = matched_points(query, train, matches);
    let mut mask = Mat::default();
    let f = opencv::calib3d::find_fundamental_mat(
        &dst,
        &src,
        opencv::calib3d::FM_RANSAC,
        epipolar_px,
        0.99,
        1000,
        &mut mask,
    )
    .map_err(Error::cv("findFundamentalMat"))?;
    if f.empty() || mask.empty() {
        return Ok(0);
    }
    let mask = mask.data_bytes().map_err(Error::cv("fundamental mask"))?;
    if mask.len() != matches.len() {
        return Ok(0);
    }
    for (o, &m) in out.iter_mut().zip(mask) {
        *o = m != 0;
    }
    Ok(out.iter().filter(|&&v| v).count())
}

/// The matched point pairs as OpenCV vectors (query side, train side).
pub fn matched_points(query: &Features, train: &Features, matches: &[Match]) -> (Vector<Point2f>, Vector<Point2f>) {
    let src: Vector<Point2f> =
        matches.iter().map(|m| Point2f::new(query.points[m.query].0, query.points[m.query].1)).collect();
    let dst: Vector<Point2f> =
        matches.iter().map(|m| Point2f::new(train.points[m.train].0, train.points[m.train].1)).collect();
    (src, dst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cross_check_keeps_mutual_best_only() {
        let d = |x: u64| [x, 0, 0, 0];
        let q = [d(0b0000), d(0b1111), d(0b0011)];
        let t = [d(0b0001), d(0b1110)];
        let mut out = Vec::new();
        Matcher::default().match_cross_checked(&q, &t, &mut out);
        // q0 -> t0 (1), q1 -> t1 (1), q2 -> t0 (1) but t0's best query is q0 (first on ties).
        assert_eq!(out, vec![Match { query: 0, train: 0, distance: 1 }, Match { query: 1, train: 1, distance: 1 }]);
    }
}
