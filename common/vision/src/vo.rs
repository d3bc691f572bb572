//! A keyframe-based monocular visual odometry in the spirit of ORB-SLAM3's tracking, the judge of
//! the comparison table: what matters about an exposure controller is whether a VO can follow
//! the camera through its frames, and this one can lose track.
//!
//! - **Initialisation**: a reference frame is kept until a later one matches it well enough with
//!   enough parallax; the two-view pose (essential matrix, five-point RANSAC) seeds a map of
//!   triangulated landmarks, with the baseline as the unit of length (monocular: scale unknown).
//! - **Tracking**: landmarks of the local map (those of the last [`LOCAL_KEYFRAMES`] keyframes)
//!   are projected with a constant-velocity prediction, matched to the frame's ORB features in a
//!   window, and the pose is found by PnP with RANSAC (OpenCV), then refined (Levenberg-Marquardt)
//!   on the inliers of a second, tighter search.
//! - **Keyframes**: when the tracked landmarks drop under [`KEYFRAME_TRACKED_RATIO`] of the last
//!   keyframe's, or after [`KEYFRAME_MAX_GAP`] frames, the frame becomes a keyframe: new
//!   landmarks are triangulated against the previous keyframe from unmatched features.
//! - **Local bundle adjustment** ([`crate::ba`]) after each keyframe, as ORB-SLAM's local
//!   mapping: the poses of the local keyframes and every landmark they see are refined together
//!   (Huber on the reprojection error, points by Schur complement), older keyframes that see
//!   those landmarks held fixed (at least two poses fixed, which holds the monocular scale);
//!   sightings still off by more than the Huber threshold afterwards are dropped.
//! - **Lost**: too few matches or PnP inliers. The map is dropped and the VO initialises again
//!   from scratch; each success after a loss counts as a relocalisation and opens a new segment.
//!
//! A frame's pose is kept relative to its reference keyframe (as ORB-SLAM writes its
//! trajectory), so the bundle adjustment's corrections to a keyframe move the frames tracked from
//! it. [`Vo::trajectory`] fits one scale to the ground truth per segment (one map: least squares
//! over its frame-to-frame translations, as evo's scale correction does for a whole run) and
//! chains the frame-to-frame motions into a trajectory for the relative pose error; a pair of
//! frames not tracked within one segment contributes no motion (identity), so being lost costs
//! RPE as well as the count.

use crate::features::{hamming, matched_points, Descriptor, Features, Match, Matcher};
use crate::geometry::Intrinsics;
use imaging::{Error, Result};
use nalgebra::{Isometry3, Matrix3x4, Matrix4, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point2f, Point3f, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use serde::Serialize;
use std::collections::VecDeque;

/// A frame with fewer ORB features than this cannot start or keep a map.
pub const MIN_FEATURES: usize = 50;
/// Initialisation: cross-checked matches with the reference needed (else the reference moves on).
pub const MIN_INIT_MATCHES: usize = 50;
/// Initialisation: landmarks that must triangulate with enough parallax.
pub const MIN_INIT_POINTS: usize = 40;
/// Initialisation: the median parallax of those landmarks must reach this (degrees).
pub const MIN_INIT_MEDIAN_PARALLAX_DEG: f64 = 2.0;
/// Initialisation: the essential matrix's pose must put this fraction of the matches in front of
/// both cameras.
pub const MIN_INIT_FRONT_FRACTION: f64 = 0.5;
/// Initialisation gives up on a reference this many frames old and takes the current frame.
pub const MAX_INIT_SPAN: usize = 20;
/// Matches accepted up to this Hamming distance (ORB-SLAM's TH_HIGH is 100, TH_LOW 50).
pub const MAX_HAMMING: u32 = 64;
/// Best match must be under this fraction of the second best in the projection search.
pub const NN_RATIO: f32 = 0.9;
/// Projection search windows, pixels: predicted, wide (a failed prediction), refine.
pub const SEARCH_PX: f32 = 15.0;
pub const SEARCH_WIDE_PX: f32 = 40.0;
pub const SEARCH_REFINE_PX: f32 = 5.0;
/// A landmark re-projecting further than this (pixels) is an outlier.
pub const REPROJ_PX: f64 = 3.0;
/// Tracking is lost under this many PnP inliers.
pub const MIN_TRACK_INLIERS: usize = 15;
/// Triangulated landmarks need rays at least this far apart (degrees).
pub const MIN_PARALLAX_DEG: f64 = 1.0;
/// Keyframes whose landmarks form the local map.
pub const LOCAL_KEYFRAMES: usize = 5;
/// A new keyframe when tracked landmarks fall under this fraction of the last keyframe's.
pub const KEYFRAME_TRACKED_RATIO: f64 = 0.7;
/// ... or this many frames after the last keyframe.
pub const KEYFRAME_MAX_GAP: usize = 8;
/// Levenberg-Marquardt steps of each local bundle adjustment.
pub const BA_ITERATIONS: usize = 10;
/// A run lost over more than this fraction of its frame pairs "stays lost": a failure.
pub const STAYS_LOST_FRACTION: f64 = 0.5;

/// What the VO made of one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Tracking {
    /// No map yet: waiting for a frame pair that initialises one.
    Initialising,
    /// The map was just made from this frame and its reference.
    Initialised,
    Tracking,
    /// Tracking failed on this frame; the map is gone and initialisation starts again.
    Lost,
}

/// Counts over a run.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct VoStats {
    pub frames: usize,
    /// Frames with a pose.
    pub tracked_frames: usize,
    /// Times tracking was lost.
    pub losses: usize,
    /// Maps made again after a loss (ORB-SLAM's relocalisations, here re-initialisations).
    pub relocalisations: usize,
    pub keyframes: usize,
    pub landmarks: usize,
}

struct Landmark {
    pos: Vector3<f64>,
    desc: Descriptor,
    /// Keyframes that saw it (the first kept, at most `MAX_VIEWS`): the bundle adjustment's
    /// observations.
    views: Vec<View>,
}

/// A sighting: keyframe id, its feature index, the pixel.
#[derive(Clone, Copy)]
struct View {
    keyframe: usize,
    feature: usize,
    px: (f32, f32),
}

/// A frame's tracked pose: world-to-camera = `rel * keyframe pose`.
#[derive(Clone, Copy, Debug)]
struct FramePose {
    segment: usize,
    keyframe: usize,
    rel: Isometry3<f64>,
}

/// Sightings a landmark keeps for the bundle adjustment.
const MAX_VIEWS: usize = 8;

struct Keyframe {
    /// Index into `Vo::kf_poses` (its world-to-camera pose).
    id: usize,
    features: Features,
    landmark_of: Vec<Option<usize>>,
}

/// Feature indices bucketed by position, for window searches.
struct Grid {
    cell: f32,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid {
    const CELL_PX: f32 = 16.0;

    fn new(f: &Features, width: usize, height: usize) -> Self {
        let cell = Self::CELL_PX;
        let cols = (width as f32 / cell).ceil().max(1.0) as usize;
        let rows = (height as f32 / cell).ceil().max(1.0) as usize;
        let mut cells = vec![Vec::new(); cols * rows];
        for (i, &(x, y)) in f.points.iter().enumerate() {
            let (c, r) = ((x / cell).max(0.0) as usize, (y / cell).max(0.0) as usize);
            cells[r.min(rows - 1) * cols + c.min(cols - 1)].push(i as u32);
        }
        Grid { cell, cols, rows, cells }
    }

    fn near(&self, x: f32, y: f32, radius: f32, mut visit: impl FnMut(usize)) {
        let lo = |v: f32| ((v - radius) / self.cell).floor().max(0.0) as usize;
        let hi = |v: f32, n: usize| (((v + radius) / self.cell).floor().max(0.0) as usize).min(n - 1);
        for r in lo(y)..=hi(y, self.rows) {
            for c in lo(x)..=hi(x, self.cols) {
                for &i in &self.cells[r * self.cols + c] {
                    visit(i as usize);
                }
            }
        }
    }
}

/// The monocular VO; feed it every frame's features in order with [`Vo::track`].
pub struct Vo {
    k: Intrinsics,
    kmat: Mat,
    matcher: Matcher,
    matches: Vec<Match>,
    reference: Option<(usize, Features)>,
    landmarks: Vec<Landmark>,
    keyframes: VecDeque<Keyframe>,
    last: Isometry3<f64>,
    velocity: Isometry3<f64>,
    /// Every keyframe's world (segment) to camera pose, by id, as the bundle adjustment left it.
    kf_poses: Vec<Isometry3<f64>>,
    /// Per frame, where tracked.
    poses: Vec<Option<FramePose>>,
    segment: usize,
    kf_tracked: usize,
    since_kf: usize,
    stats: VoStats,
    /// Per-landmark stamp for de-duplicating the local map, and the last stamp given.
    stamp: Vec<usize>,
    tag: usize,
}

impl Vo {
    pub fn new(k: Intrinsics) -> Result<Self> {
        let rows = [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]];
        let kmat = Mat::from_slice_2d(&rows).map_err(Error::cv("camera matrix"))?;
        Ok(Vo {
            k,
            kmat,
            matcher: Matcher::default(),
            matches: Vec::new(),
            reference: None,
            landmarks: Vec::new(),
            keyframes: VecDeque::new(),
            last: Isometry3::identity(),
            velocity: Isometry3::identity(),
            kf_poses: Vec::new(),
            poses: Vec::new(),
            segment: 0,
            kf_tracked: 0,
            since_kf: 0,
            stats: VoStats::default(),
            stamp: Vec::new(),
            tag: 0,
        })
    }

    pub fn stats(&self) -> VoStats {
        VoStats { frames: self.poses.len(), tracked_frames: self.poses.iter().flatten().count(), ..self.stats.clone() }
    }

    /// Takes the next frame's features.
    pub fn track(&mut self, f: &Features) -> Result<Tracking> {
        if f.points.len() != f.descriptors.len() {
            return Err(Error::invalid(
                "VO features",
                format!("{} points but {} descriptors", f.points.len(), f.descriptors.len()),
            ));
        }
        let idx = self.poses.len();
        let (state, pose) = if self.keyframes.is_empty() {
            match self.initialise(idx, f)? {
                Some(p) => (Tracking::Initialised, Some(p)),
                None => (Tracking::Initialising, None),
            }
        } else {
            match self.track_map(f)? {
                Some(p) => (Tracking::Tracking, Some(p)),
                None => {
                    self.lose(idx, f);
                    (Tracking::Lost, None)
                }
            }
        };
        self.poses.push(pose);
        Ok(state)
    }

    /// Frame `i`'s segment and world-to-camera pose, where tracked.
    fn pose(&self, i: usize) -> Option<(usize, Isometry3<f64>)> {
        self.poses[i].map(|p| (p.segment, p.rel * self.kf_poses[p.keyframe]))
    }

    fn lose(&mut self, idx: usize, f: &Features) {
        self.stats.losses += 1;
        self.keyframes.clear();
        self.landmarks.clear();
        self.reference = (f.len() >= MIN_FEATURES).then(|| (idx, f.clone()));
    }

    fn initialise(&mut self, idx: usize, f: &Features) -> Result<Option<FramePose>> {
        if f.len() < MIN_FEATURES {
            self.reference = None;
            return Ok(None);
        }
        let Some((ridx, rf)) = self.reference.take() else {
            self.reference = Some((idx, f.clone()));
            return Ok(None);
        };
        if idx - ridx > MAX_INIT_SPAN {
            self.reference = Some((idx, f.clone()));
            return Ok(None);
        }
        self.matcher.match_cross_checked(&f.descriptors, &rf.descriptors, &mut self.matches);
        self.matches.retain(|m| m.distance <= MAX_HAMMING);
        if self.matches.len() < MIN_INIT_MATCHES {
            self.reference = Some((idx, f.clone()));
            return Ok(None);
        }
        let Some(t1) = self.essential(f, &rf)? else {
            self.reference = Some((ridx, rf));
            return Ok(None);
        };
        let t0 = Isometry3::identity();
        let mut points = Vec::new();
        for m in &self.matches {
            if let Some((x, cos)) = self.triangulate(&[(t0, rf.points[m.train]), (t1, f.points[m.query])]) {
                points.push((x, cos, m.query, m.train));
            }
        }
        let mut cosines: Vec<f64> = points.iter().map(|p| p.1).collect();
        cosines.sort_by(f64::total_cmp);
        let median_cos = cosines.get(cosines.len() / 2).copied().unwrap_or(1.0);
        if points.len() < MIN_INIT_POINTS || median_cos > MIN_INIT_MEDIAN_PARALLAX_DEG.to_radians().cos() {
            // Not enough parallax yet: keep the reference and wait for more baseline.
            self.reference = Some((ridx, rf));
            return Ok(None);
        }
        let (k0, k1) = (self.kf_poses.len(), self.kf_poses.len() + 1);
        self.kf_poses.extend([t0, t1]);
        let (mut lm_ref, mut lm_cur) = (vec![None; rf.len()], vec![None; f.len()]);
        for (x, _, q, t) in points {
            lm_ref[t] = Some(self.landmarks.len());
            lm_cur[q] = Some(self.landmarks.len());
            let views = vec![
                View { keyframe: k0, feature: t, px: rf.points[t] },
                View { keyframe: k1, feature: q, px: f.points[q] },
            ];
            self.landmarks.push(Landmark { pos: x, desc: f.descriptors[q], views });
        }
        let tracked = self.landmarks.len();
        self.keyframes.push_back(Keyframe { id: k0, features: rf, landmark_of: lm_ref });
        self.keyframes.push_back(Keyframe { id: k1, features: f.clone(), landmark_of: lm_cur });
        self.stats.keyframes += 2;
        self.stats.landmarks += tracked;
        if self.segment > 0 {
            self.stats.relocalisations += 1;
        }
        self.segment += 1;
        let at = |keyframe| FramePose { segment: self.segment, keyframe, rel: Isometry3::identity() };
        self.poses[ridx] = Some(at(k0));
        self.last = t1;
        // One frame apart the init motion is the velocity; over a longer span assume none.
        self.velocity = if idx - ridx == 1 { t1 } else { Isometry3::identity() };
        self.kf_tracked = tracked;
        self.since_kf = 0;
        Ok(Some(at(k1)))
    }

    /// The second view's pose (`x1 = R x0 + t`, |t| = 1) from the essential matrix of the current
    /// matches (OpenCV's five-point RANSAC, 1 px, and recoverPose's cheirality test).
    fn essential(&self, cur: &Features, reference: &Features) -> Result<Option<Isometry3<f64>>> {
        let (p1, p0) = matched_points(cur, reference, &self.matches);
        let mut mask = Mat::default();
        let e = opencv::calib3d::find_essential_mat(
            &p0,
            &p1,
            &self.kmat,
            opencv::calib3d::RANSAC,
            0.999,
            1.0,
            1000,
            &mut mask,
        )
        .map_err(Error::cv("findEssentialMat"))?;
        if e.rows() != 3 || e.cols() != 3 {
            return Ok(None);
        }
        let (mut r, mut t) = (Mat::default(), Mat::default());
        let good = opencv::calib3d::recover_pose_estimated(&e, &p0, &p1, &self.kmat, &mut r, &mut t, &mut mask)
            .map_err(Error::cv("recoverPose"))?;
        // A wrong decomposition leaves many matches behind a camera: ask for most in front.
        if (good as usize) < MIN_INIT_POINTS || (good as f64) < MIN_INIT_FRONT_FRACTION * self.matches.len() as f64 {
            return Ok(None);
        }
        let mut rvec = Mat::default();
        opencv::calib3d::rodrigues(&r, &mut rvec, &mut opencv::core::no_array()).map_err(Error::cv("Rodrigues"))?;
        from_rt(&rvec, &t)
    }

    /// Linear (DLT) triangulation of a point seen from world-to-camera poses, kept when in front
    /// of every view, re-projecting within `REPROJ_PX` in each and with enough parallax between
    /// the first and the last view. Returns the point and that parallax's cosine.
    fn triangulate(&self, views: &[(Isometry3<f64>, (f32, f32))]) -> Option<(Vector3<f64>, f64)> {
        let k = &self.k;
        let mut ata = Matrix4::zeros();
        for (t, p) in views {
            let (x, y) = ((p.0 as f64 - k.cx) / k.fx, (p.1 as f64 - k.cy) / k.fy);
            let m: Matrix3x4<f64> = t.to_homogeneous().fixed_rows::<3>(0).into_owned();
            for r in [m.row(2) * x - m.row(0), m.row(2) * y - m.row(1)] {
                ata += r.transpose() * r;
            }
        }
        let eig = nalgebra::SymmetricEigen::new(ata);
        let (i, _) = eig.eigenvalues.argmin();
        let h = eig.eigenvectors.column(i);
        if h[3].abs() < 1e-12 {
            return None;
        }
        let x = Vector3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        if !views.iter().all(|(t, p)| self.reprojects(t, &x, *p)) {
            return None;
        }
        let (first, last) = (views.first()?, views.last()?);
        let (ca, cb) = (first.0.inverse().translation.vector, last.0.inverse().translation.vector);
        let cos = (x - ca).normalize().dot(&(x - cb).normalize());
        (cos < MIN_PARALLAX_DEG.to_radians().cos()).then_some((x, cos))
    }

    /// Landmarks `ids` projected with `pose` and matched to features of `f` within `radius`:
    /// (landmark, feature) pairs, one landmark per feature (the closest descriptor).
    fn search(
        &self,
        ids: &[usize],
        pose: &Isometry3<f64>,
        f: &Features,
        grid: &Grid,
        radius: f32,
    ) -> Vec<(usize, usize)> {
        let k = &self.k;
        let mut best_for: Vec<Option<(u32, usize)>> = vec![None; f.len()];
        for &l in ids {
            let Some((u, v)) = self.project(pose, &self.landmarks[l].pos) else { continue };
            let (u, v) = (u as f32, v as f32);
            if !(u >= 0.0 && v >= 0.0 && u < k.width as f32 && v < k.height as f32) {
                continue;
            }
            let (mut d1, mut d2, mut j1) = (u32::MAX, u32::MAX, usize::MAX);
            let desc = &self.landmarks[l].desc;
            grid.near(u, v, radius, |j| {
                let (x, y) = f.points[j];
                if (x - u).powi(2) + (y - v).powi(2) > radius * radius {
                    return;
                }
                let d = hamming(desc, &f.descriptors[j]);
                if d < d1 {
                    (d2, d1, j1) = (d1, d, j);
                } else if d < d2 {
                    d2 = d;
                }
            });
            if d1 > MAX_HAMMING || (d2 != u32::MAX && d1 as f32 >= NN_RATIO * d2 as f32) {
                continue;
            }
            if best_for[j1].is_none_or(|(d, _)| d1 < d) {
                best_for[j1] = Some((d1, l));
            }
        }
        best_for.iter().enumerate().filter_map(|(j, b)| b.map(|(_, l)| (l, j))).collect()
    }

    fn local_map(&mut self) -> Vec<usize> {
        self.stamp.resize(self.landmarks.len(), 0);
        let mut ids = Vec::new();
        self.tag += 1;
        let tag = self.tag;
        for kf in &self.keyframes {
            for &l in kf.landmark_of.iter().flatten() {
                if self.stamp[l] != tag {
                    self.stamp[l] = tag;
                    ids.push(l);
                }
            }
        }
        ids
    }

    /// (landmark, feature) pairs as OpenCV's object and image points.
    fn correspondences(&self, pairs: &[(usize, usize)], f: &Features) -> (Vector<Point3f>, Vector<Point2f>) {
        let obj = pairs
            .iter()
            .map(|&(l, _)| {
                let p = self.landmarks[l].pos;
                Point3f::new(p.x as f32, p.y as f32, p.z as f32)
            })
            .collect();
        let img = pairs.iter().map(|&(_, j)| Point2f::new(f.points[j].0, f.points[j].1)).collect();
        (obj, img)
    }

    /// The pose from PnP with RANSAC started at `guess`; none under `MIN_TRACK_INLIERS` inliers.
    fn pnp(&self, pairs: &[(usize, usize)], f: &Features, guess: &Isometry3<f64>) -> Result<Option<Isometry3<f64>>> {
        let (obj, img) = self.correspondences(pairs, f);
        let (mut rvec, mut tvec) = to_rt(guess)?;
        let mut inliers = Vector::<i32>::new();
        let ok = opencv::calib3d::solve_pnp_ransac(
            &obj,
            &img,
            &self.kmat,
            &opencv::core::no_array(),
            &mut rvec,
            &mut tvec,
            true,
            100,
            REPROJ_PX as f32,
            0.99,
            &mut inliers,
            opencv::calib3d::SOLVEPNP_ITERATIVE,
        )
        .map_err(Error::cv("solvePnPRansac"))?;
        if !ok || inliers.len() < MIN_TRACK_INLIERS {
            return Ok(None);
        }
        from_rt(&rvec, &tvec)
    }

    fn refine(&self, pairs: &[(usize, usize)], f: &Features, pose: &Isometry3<f64>) -> Result<Option<Isometry3<f64>>> {
        let (obj, img) = self.correspondences(pairs, f);
        let (mut rvec, mut tvec) = to_rt(pose)?;
        let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 20, 1e-9)
            .map_err(Error::cv("TermCriteria"))?;
        opencv::calib3d::solve_pnp_refine_lm(
            &obj,
            &img,
            &self.kmat,
            &opencv::core::no_array(),
            &mut rvec,
            &mut tvec,
            criteria,
        )
        .map_err(Error::cv("solvePnPRefineLM"))?;
        from_rt(&rvec, &tvec)
    }

    /// The pixel a world point falls on from `pose`; none behind the camera.
    fn project(&self, pose: &Isometry3<f64>, x: &Vector3<f64>) -> Option<(f64, f64)> {
        let (k, c) = (&self.k, pose * nalgebra::Point3::from(*x));
        (c.z > 1e-6).then(|| (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy))
    }

    /// Whether `x` seen from `pose` lands within `REPROJ_PX` of pixel `p`.
    fn reprojects(&self, pose: &Isometry3<f64>, x: &Vector3<f64>, p: (f32, f32)) -> bool {
        self.project(pose, x)
            .is_some_and(|(u, v)| (u - p.0 as f64).powi(2) + (v - p.1 as f64).powi(2) <= REPROJ_PX * REPROJ_PX)
    }

    fn track_map(&mut self, f: &Features) -> Result<Option<FramePose>> {
        if f.len() < MIN_FEATURES {
            return Ok(None);
        }
        let ids = self.local_map();
        let grid = Grid::new(f, self.k.width, self.k.height);
        let pred = self.velocity * self.last;
        let mut pairs = self.search(&ids, &pred, f, &grid, SEARCH_PX);
        let mut guess = pred;
        if pairs.len() < 3 * MIN_TRACK_INLIERS {
            // The motion changed: search wider around the last pose.
            guess = self.last;
            pairs = self.search(&ids, &guess, f, &grid, SEARCH_WIDE_PX);
        }
        if pairs.len() < MIN_TRACK_INLIERS {
            return Ok(None);
        }
        let Some(pose) = self.pnp(&pairs, f, &guess)? else { return Ok(None) };
        // A tighter search with the found pose gathers the map points it missed; refine on those
        // that re-project within the threshold.
        let pairs: Vec<(usize, usize)> = self
            .search(&ids, &pose, f, &grid, SEARCH_REFINE_PX)
            .into_iter()
            .filter(|&(l, j)| self.reprojects(&pose, &self.landmarks[l].pos, f.points[j]))
            .collect();
        if pairs.len() < MIN_TRACK_INLIERS {
            return Ok(None);
        }
        let Some(pose) = self.refine(&pairs, f, &pose)? else { return Ok(None) };
        let pairs: Vec<(usize, usize)> =
            pairs.into_iter().filter(|&(l, j)| self.reprojects(&pose, &self.landmarks[l].pos, f.points[j])).collect();
        if pairs.len() < MIN_TRACK_INLIERS {
            return Ok(None);
        }
        for &(l, j) in &pairs {
            // Exposure changes appearance: keep the newest look of each landmark.
            self.landmarks[l].desc = f.descriptors[j];
        }
        self.velocity = pose * self.last.inverse();
        self.last = pose;
        self.since_kf += 1;
        let tracked = pairs.len();
        let segment = self.segment;
        if self.since_kf >= KEYFRAME_MAX_GAP || (tracked as f64) < KEYFRAME_TRACKED_RATIO * self.kf_tracked as f64 {
            let keyframe = self.keyframe(f, &pose, &pairs);
            self.last = self.kf_poses[keyframe];
            return Ok(Some(FramePose { segment, keyframe, rel: Isometry3::identity() }));
        }
        let keyframe = self.keyframes.back().expect("tracking implies keyframes").id;
        Ok(Some(FramePose { segment, keyframe, rel: pose * self.kf_poses[keyframe].inverse() }))
    }

    /// Makes the frame a keyframe (its id returned): new landmarks from its unmatched features
    /// matched with the previous keyframe's unmatched ones, then the local bundle adjustment.
    fn keyframe(&mut self, f: &Features, pose: &Isometry3<f64>, pairs: &[(usize, usize)]) -> usize {
        let id = self.kf_poses.len();
        self.kf_poses.push(*pose);
        let mut landmark_of = vec![None; f.len()];
        for &(l, j) in pairs {
            landmark_of[j] = Some(l);
        }
        let prev = self.keyframes.back().expect("tracking implies keyframes");
        let prev_pose = self.kf_poses[prev.id];
        let free_cur: Vec<usize> = (0..f.len()).filter(|&j| landmark_of[j].is_none()).collect();
        let free_prev: Vec<usize> = (0..prev.features.len()).filter(|&j| prev.landmark_of[j].is_none()).collect();
        let dq: Vec<Descriptor> = free_cur.iter().map(|&j| f.descriptors[j]).collect();
        let dt: Vec<Descriptor> = free_prev.iter().map(|&j| prev.features.descriptors[j]).collect();
        let mut matches = Vec::new();
        self.matcher.match_cross_checked(&dq, &dt, &mut matches);
        let mut new_prev = Vec::new();
        let mut added = 0;
        for m in matches.iter().filter(|m| m.distance <= MAX_HAMMING) {
            let (jc, jp) = (free_cur[m.query], free_prev[m.train]);
            let (pp, pc) = (prev.features.points[jp], f.points[jc]);
            if let Some((x, _)) = self.triangulate(&[(prev_pose, pp), (*pose, pc)]) {
                let l = self.landmarks.len() + added;
                landmark_of[jc] = Some(l);
                let views =
                    vec![View { keyframe: prev.id, feature: jp, px: pp }, View { keyframe: id, feature: jc, px: pc }];
                new_prev.push((jp, l, Landmark { pos: x, desc: f.descriptors[jc], views }));
                added += 1;
            }
        }
        // Landmarks tracked since older keyframes: this sighting joins theirs.
        for &(l, j) in pairs {
            let views = &mut self.landmarks[l].views;
            if views.len() >= MAX_VIEWS {
                views.remove(1);
            }
            views.push(View { keyframe: id, feature: j, px: f.points[j] });
        }
        let prev = self.keyframes.back_mut().expect("tracking implies keyframes");
        for &(jp, l, _) in &new_prev {
            prev.landmark_of[jp] = Some(l);
        }
        self.landmarks.extend(new_prev.into_iter().map(|(_, _, lm)| lm));
        self.stats.landmarks += added;
        self.keyframes.push_back(Keyframe { id, features: f.clone(), landmark_of });
        while self.keyframes.len() > LOCAL_KEYFRAMES {
            self.keyframes.pop_front();
        }
        self.stats.keyframes += 1;
        self.kf_tracked = pairs.len() + added;
        self.since_kf = 0;
        self.local_ba();
        id
    }

    /// The local bundle adjustment: the local keyframes' poses and their landmarks refined, the
    /// older keyframes that see those landmarks fixed (and the oldest local ones, until two are
    /// fixed: the monocular scale needs two); sightings left off by more than the Huber
    /// threshold, or behind their camera, are dropped from the landmark and its keyframe.
    fn local_ba(&mut self) {
        let ids = self.local_map();
        if ids.is_empty() {
            return;
        }
        let mut slot_of: std::collections::HashMap<usize, usize> = Default::default();
        let (mut kfs, mut fixed) = (Vec::new(), Vec::new());
        let mut add = |kf: usize, fix: bool, kfs: &mut Vec<usize>, fixed: &mut Vec<bool>| {
            *slot_of.entry(kf).or_insert_with(|| {
                kfs.push(kf);
                fixed.push(fix);
                kfs.len() - 1
            })
        };
        for kf in &self.keyframes {
            add(kf.id, false, &mut kfs, &mut fixed);
        }
        let mut observations = Vec::new();
        for (p, &l) in ids.iter().enumerate() {
            for v in &self.landmarks[l].views {
                let pose = add(v.keyframe, true, &mut kfs, &mut fixed);
                let px = nalgebra::Vector2::new(v.px.0 as f64, v.px.1 as f64);
                observations.push(crate::ba::Observation { pose, point: p, px });
            }
        }
        let mut held = fixed.iter().filter(|&&f| f).count();
        for f in fixed.iter_mut().take(self.keyframes.len()) {
            if held >= 2 {
                break;
            }
            if !*f {
                *f = true;
                held += 1;
            }
        }
        let mut problem = crate::ba::Problem {
            k: self.k,
            poses: kfs.iter().map(|&k| self.kf_poses[k]).collect(),
            fixed,
            points: ids.iter().map(|&l| self.landmarks[l].pos).collect(),
            observations,
        };
        let (_, dropped) = problem.solve_dropping_outliers(BA_ITERATIONS);
        for (i, &kf) in kfs.iter().enumerate() {
            if !problem.fixed[i] {
                self.kf_poses[kf] = problem.poses[i];
            }
        }
        let still_off =
            problem.observations.iter().filter(|o| problem.error(o).is_none_or(|e| e.norm() > crate::ba::HUBER_PX));
        let bad: Vec<(usize, usize)> = dropped.iter().chain(still_off).map(|o| (ids[o.point], kfs[o.pose])).collect();
        for (p, &l) in ids.iter().enumerate() {
            self.landmarks[l].pos = problem.points[p];
        }
        for (l, kf) in bad {
            let views = &mut self.landmarks[l].views;
            let Some(at) = views.iter().position(|v| v.keyframe == kf) else { continue };
            let v = views.remove(at);
            if let Some(k) = self.keyframes.iter_mut().find(|k| k.id == kf) {
                if k.landmark_of[v.feature] == Some(l) {
                    k.landmark_of[v.feature] = None;
                }
            }
        }
    }

    /// Frame pairs `(i, i + 1)` tracked within one segment.
    pub fn tracked_pairs(&self) -> usize {
        self.poses.windows(2).filter(|w| matches!((w[0], w[1]), (Some(a), Some(b)) if a.segment == b.segment)).count()
    }

    /// The camera-to-world trajectory over the frames seen, starting at `gt[0]`: within a
    /// segment each frame-to-frame motion at its segment's scale (one per map; least squares
    /// against the ground truth's frame-to-frame translations), elsewhere no motion. `gt` holds
    /// the camera-to-world ground truth of the same frames.
    pub fn trajectory(&self, gt: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
        let n = self.poses.len().min(gt.len());
        let rel = |i: usize| match (self.pose(i), self.pose(i + 1)) {
            (Some((s, a)), Some((t, b))) if s == t => Some((s, a * b.inverse())),
            _ => None,
        };
        let mut fit: std::collections::HashMap<usize, (f64, f64)> = Default::default();
        for i in 0..n.saturating_sub(1) {
            if let Some((w, e)) = rel(i) {
                let g = gt[i].inverse() * gt[i + 1];
                let f = fit.entry(w).or_default();
                f.0 += e.translation.vector.dot(&g.translation.vector);
                f.1 += e.translation.vector.norm_squared();
            }
        }
        let scale =
            |w| fit.get(&w).map_or(0.0, |&(num, den): &(f64, f64)| if den > 0.0 { (num / den).max(0.0) } else { 0.0 });
        let mut out = Vec::with_capacity(n);
        if n == 0 {
            return out;
        }
        out.push(gt[0]);
        for i in 0..n - 1 {
            let step = match rel(i) {
                Some((w, e)) => Isometry3::from_parts(Translation3::from(e.translation.vector * scale(w)), e.rotation),
                None => Isometry3::identity(),
            };
            let next = out[i] * step;
            out.push(next);
        }
        out
    }
}

fn to_rt(p: &Isometry3<f64>) -> Result<(Mat, Mat)> {
    let r = p.rotation.scaled_axis();
    let t = p.translation.vector;
    let rvec = Mat::from_slice_2d(&[[r.x], [r.y], [r.z]]).map_err(Error::cv("rvec"))?;
    let tvec = Mat::from_slice_2d(&[[t.x], [t.y], [t.z]]).map_err(Error::cv("tvec"))?;
    Ok((rvec, tvec))
}

fn from_rt(rvec: &Mat, tvec: &Mat) -> Result<Option<Isometry3<f64>>> {
    let read = |m: &Mat, what: &'static str| -> Result<Vector3<f64>> {
        if m.total() != 3 {
            return Err(Error::invalid(what, format!("{} values, expected 3", m.total())));
        }
        Ok(Vector3::new(
            *m.at::<f64>(0).map_err(Error::cv(what))?,
            *m.at::<f64>(1).map_err(Error::cv(what))?,
            *m.at::<f64>(2).map_err(Error::cv(what))?,
        ))
    };
    let (r, t) = (read(rvec, "rvec")?, read(tvec, "tvec")?);
    if !r.iter().chain(t.iter()).all(|v| v.is_finite()) {
        return Ok(None);
    }
    Ok(Some(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(r))))
}

#[cfg(test)]
mod tests {
    use super::*;
    use imaging::trajectory::relative_pose_error;
    use rand::{Rng, SeedableRng};

    fn camera() -> Intrinsics {
        Intrinsics { fx: 200.0, fy: 200.0, cx: 128.0, cy: 96.0, width: 256, height: 192 }
    }

    /// A camera walking forward with a sway through a field of points, each with its own
    /// descriptor: the features a perfect detector would give, with `noise_px` of jitter.
    fn walk(frames: usize, noise_px: f64, seed: u64) -> (Vec<Features>, Vec<Isometry3<f64>>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let points: Vec<(Vector3<f64>, Descriptor)> = (0..3000)
            .map(|_| {
                let p = Vector3::new(rng.gen_range(-6.0..6.0), rng.gen_range(-3.0..3.0), rng.gen_range(2.0..30.0));
                (p, [rng.gen(), rng.gen(), rng.gen(), rng.gen()])
            })
            .collect();
        let k = camera();
        let (mut feats, mut gt) = (Vec::new(), Vec::new());
        for i in 0..frames {
            let s = i as f64;
            // Camera-to-world: forward 0.1 a frame, swaying sideways, yawing a little.
            let pose = Isometry3::from_parts(
                Translation3::new(0.3 * (s / 10.0).sin(), 0.0, 0.1 * s),
                UnitQuaternion::from_euler_angles(0.0, 0.05 * (s / 10.0).cos(), 0.0),
            );
            let mut f = Features::default();
            for (p, d) in &points {
                let c = pose.inverse() * nalgebra::Point3::from(*p);
                if c.z < 0.5 {
                    continue;
                }
                let u = k.fx * c.x / c.z + k.cx + rng.gen_range(-noise_px..=noise_px);
                let v = k.fy * c.y / c.z + k.cy + rng.gen_range(-noise_px..=noise_px);
                if u >= 0.0 && v >= 0.0 && u < k.width as f64 && v < k.height as f64 && f.len() < 1000 {
                    f.points.push((u as f32, v as f32));
                    f.descriptors.push(*d);
                }
            }
            feats.push(f);
            gt.push(pose);
        }
        (feats, gt)
    }

    /// RMSE of the translation RPE over the pairs after the map was made, the VO's counts, the
    /// pairs it tracked, and the no-motion RMSE over the same pairs.
    fn rpe_of(feats: &[Features], gt: &[Isometry3<f64>]) -> (f64, VoStats, usize, f64) {
        let mut vo = Vo::new(camera()).unwrap();
        for f in feats {
            vo.track(f).unwrap();
        }
        let est = vo.trajectory(gt);
        // The reference frame of the first map has a pose too; the pairs start at the frame
        // that made the map.
        let start = vo.poses.windows(2).position(|w| w[0].is_some() && w[1].is_some()).expect("a map was made");
        let still = relative_pose_error(&gt[start..], &vec![gt[start]; gt.len() - start]).0;
        (relative_pose_error(&gt[start..], &est[start..]).0, vo.stats(), vo.tracked_pairs(), still)
    }

    #[test]
    fn tracks_a_walk_to_a_small_fraction_of_its_step() {
        let (feats, gt) = walk(80, 0.0, 1);
        let (rmse, stats, tracked, still) = rpe_of(&feats, &gt);
        // Initialisation waits for parallax (about 15 frames here); after that every pair is
        // tracked, and exactly detected points give all but exact motion.
        assert_eq!(stats.losses, 0, "{stats:?}");
        assert!(tracked >= 60, "{tracked} pairs tracked, {stats:?}");
        assert!(rmse < 1e-3 * still, "RMSE {rmse} against {still} for no motion");
        // Half a pixel of jitter: still tracked throughout, the error a few % of the step (5.5%
        // measured, one scale for the whole map).
        let (feats, gt) = walk(80, 0.5, 2);
        let (rmse, stats, tracked, still) = rpe_of(&feats, &gt);
        assert!(stats.losses == 0 && tracked >= 55, "{tracked} tracked, {stats:?}");
        assert!(rmse < 0.15 * still, "RMSE {rmse} against {still} for no motion");
    }

    #[test]
    fn features_that_vanish_lose_track_and_a_new_map_is_made() {
        let (mut feats, gt) = walk(80, 0.0, 3);
        let (_, _, clean, _) = rpe_of(&feats, &gt);
        for f in &mut feats[40..46] {
            *f = Features::default();
        }
        let (_, stats, tracked, _) = rpe_of(&feats, &gt);
        assert_eq!((stats.losses, stats.relocalisations), (1, 1), "{stats:?}");
        // The 7 pairs into and through the gap, then a new initialisation's wait.
        assert!(tracked + 7 <= clean && tracked > 30, "{tracked} tracked, {clean} without the gap");
    }

    #[test]
    fn the_trajectory_takes_each_segments_scale_and_no_motion_where_lost() {
        let (_, gt) = walk(30, 0.0, 4);
        let mut vo = Vo::new(camera()).unwrap();
        // Segment 1 at half scale, frame 12 lost, segment 2 at three times the scale. Even frames
        // are keyframes, odd ones held relative to the keyframe before them.
        for (i, g) in gt.iter().enumerate() {
            let s = if i < 12 { 0.5 } else { 3.0 };
            let scaled = Isometry3::from_parts(Translation3::from(g.translation.vector * s), g.rotation).inverse();
            let segment = if i < 12 { 1 } else { 2 };
            let pose = if i % 2 == 0 || i == 13 {
                vo.kf_poses.push(scaled);
                FramePose { segment, keyframe: vo.kf_poses.len() - 1, rel: Isometry3::identity() }
            } else {
                let keyframe = vo.kf_poses.len() - 1;
                FramePose { segment, keyframe, rel: scaled * vo.kf_poses[keyframe].inverse() }
            };
            vo.poses.push((i != 12).then_some(pose));
        }
        vo.segment = 2;
        let est = vo.trajectory(&gt);
        for i in 0..gt.len() - 1 {
            let e = (gt[i].inverse() * gt[i + 1]).inverse() * (est[i].inverse() * est[i + 1]);
            let want = if i == 11 || i == 12 { (gt[i].inverse() * gt[i + 1]).translation.vector.norm() } else { 0.0 };
            assert!((e.translation.vector.norm() - want).abs() < 1e-9, "pair {i}: {e:?}");
        }
    }
}
