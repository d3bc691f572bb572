//! The paper's three rewards, computed on the 256x192 synthesised frame and its predecessor.
//!
//! - stat: `-|m1 - target|^0.5 - w_flicker |m1 - m0|^0.5`, m the mean normalised intensity;
//! - feat: `w_detect * n_detect + w_match * n_inliers` with ORB on the current 8-bit frame,
//!   cross-checked Hamming matches against the previous frame's features (kept from the previous
//!   step, never recomputed) and RANSAC-homography inliers;
//! - pose: `-w_rot * min(rot_err, rot_cap) - w_trans * trans_err` against the ground-truth
//!   relative pose. When no pose can be recovered the reward is [`RewardConfig::pose_failure`],
//!   the worst value the formula can take (`-(w_rot * rot_cap + 2 w_trans)`), never NaN; with
//!   `w_fail_links` > 0 (not the paper's) plus that per match a fundamental matrix verifies,
//!   so a policy that lost the pose still learns which way keeps the features.
//!
//! - track (expo's, not the paper's): `w_track * n_tracks`, `n_tracks` the features of the
//!   current frame tracked through the last `track_frames` frames: each link a cross-checked
//!   match verified by a RANSAC fundamental matrix (`epipolar_px`). A feature matched and
//!   verified against the previous frame continues that feature's track; any other starts one
//!   of length 1. What it prices is what a VO's tracking needs: the same points found again,
//!   frame after frame, where they should be. A frame the exposure jumped on (descriptors
//!   change) or burnt out (corners move with the glare's edge, and fail the epipolar check)
//!   breaks tracks, and a held frame's detections alone earn nothing. It needs no ground truth,
//!   so it trains on a robot's own brackets as well.
//!
//! Beyond the paper, any kind may add `-w_over * over^0.5`, `over` the fraction of pixels above
//! 98% of full scale (what the evaluation counts as over-exposed). Its default weight is 0, the
//! paper's rewards. A mean-intensity reward alone is blind to where the light is: a dark corridor
//! with a sunlit door at its end averages to mid-grey with the door burnt out, and ORB-SLAM3
//! loses track in glare where it forgives under-exposure (measured on the corridor scene, see
//! models/drl-stat.md). The term prices the burnt-out pixels themselves.

use imaging::image::Image;
use imaging::{Error, Result};
use nalgebra::Isometry3;
pub use settings::reward::{RewardConfig, RewardKind, OVER_LEVEL};
use vision::features::{fundamental_inliers, homography_inliers, Features, Match, Matcher, Orb};
use vision::geometry::{pose_errors, relative_pose, Intrinsics};

/// What one reward evaluation measured, beside the reward itself.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardInfo {
    pub reward: f64,
    pub mean: f64,
    /// Fraction of pixels above 98% of full scale, counted only where the reward prices it
    /// (`w_over` > 0: no extra pass over the frame on the paper's rewards).
    pub over: Option<f64>,
    pub n_detect: usize,
    pub n_inliers: usize,
    /// Features tracked through the last `track_frames` frames (track reward).
    pub n_tracks: usize,
    /// Rotation and translation errors (pose reward, when a pose was recovered).
    pub rot_err: Option<f64>,
    pub trans_err: Option<f64>,
}

/// Per-episode state of a reward: the previous frame's mean and features.
pub struct Reward {
    pub cfg: RewardConfig,
    orb: Option<Orb>,
    matcher: Matcher,
    prev: Features,
    cur: Features,
    matches: Vec<Match>,
    prev_mean: f64,
    u8buf: Image<u8>,
    intrinsics: Option<Intrinsics>,
    described: usize,
    /// Track lengths (frames) of the previous and current frame's features (track reward).
    prev_len: Vec<u32>,
    cur_len: Vec<u32>,
    verified: Vec<bool>,
}

impl Reward {
    pub fn new(cfg: RewardConfig, intrinsics: Option<Intrinsics>) -> Result<Self> {
        if cfg.kind == RewardKind::Pose && intrinsics.is_none() {
            return Err(Error::invalid("reward", "the pose reward needs camera intrinsics (camera.txt)"));
        }
        cfg.validate()?;
        let orb = if cfg.kind.needs_features() { Some(Orb::new(cfg.orb_features)?) } else { None };
        Ok(Reward {
            cfg,
            orb,
            matcher: Matcher::default(),
            prev: Features::default(),
            cur: Features::default(),
            matches: Vec::new(),
            prev_mean: 0.0,
            u8buf: Image::default(),
            intrinsics,
            described: 0,
            prev_len: Vec::new(),
            cur_len: Vec::new(),
            verified: Vec::new(),
        })
    }

    fn features_of(&mut self, frame: &Image<u16>) -> Result<()> {
        if let Some(orb) = self.orb.as_mut() {
            frame.to_u8_into(&mut self.u8buf);
            orb.detect(&self.u8buf, &mut self.cur)?;
            self.described += 1;
        }
        Ok(())
    }

    /// Frames whose ORB features were computed so far (each frame once: the previous frame's
    /// features are kept, not recomputed).
    pub fn frames_described(&self) -> usize {
        self.described
    }

    /// After a step of a feature-based reward: the newest frame's features, the previous
    /// frame's, and their cross-checked matches (query = newest).
    pub fn last(&self) -> (&Features, &Features, &[Match]) {
        // `step` moved the newest features into `prev`, ready for the next step.
        (&self.prev, &self.cur, &self.matches)
    }

    /// Which of the newest matches a fundamental matrix keeps (into `verified`), and how many.
    fn verify(&mut self, epipolar_px: f64) -> Result<usize> {
        fundamental_inliers(&self.cur, &self.prev, &self.matches, epipolar_px, &mut self.verified)
    }

    /// Track lengths of the newest features from the verified matches (a verified match
    /// continues the previous feature's track, any other feature starts one), made the previous
    /// frame's for the next step; returns how many reach `frames`.
    fn extend_tracks(&mut self, frames: usize) -> usize {
        self.cur_len.clear();
        self.cur_len.resize(self.cur.len(), 1);
        for (m, &ok) in self.matches.iter().zip(&self.verified) {
            if ok {
                // `prev_len` has the previous frame's lengths (begin or the last step).
                self.cur_len[m.query] = self.prev_len.get(m.train).copied().unwrap_or(1) + 1;
            }
        }
        std::mem::swap(&mut self.prev_len, &mut self.cur_len);
        self.prev_len.iter().filter(|&&l| l as usize >= frames).count()
    }

    /// Starts an episode at `frame` (its features become the "previous" ones).
    pub fn begin(&mut self, frame: &Image<u16>) -> Result<()> {
        self.prev_mean = frame.mean_normalised();
        self.features_of(frame)?;
        std::mem::swap(&mut self.prev, &mut self.cur);
        self.prev_len.clear();
        self.prev_len.resize(self.prev.len(), 1);
        Ok(())
    }

    /// Reward for moving to `frame`; `gt` is the ground-truth relative motion from the previous
    /// frame (pose reward only).
    pub fn step(&mut self, frame: &Image<u16>, gt: Option<&Isometry3<f64>>) -> Result<RewardInfo> {
        let mean = frame.mean_normalised();
        let over = (self.cfg.w_over > 0.0).then(|| frame.fraction_above(OVER_LEVEL));
        let mut info = RewardInfo { mean, over, ..Default::default() };
        let c = self.cfg.clone();
        match c.kind {
            RewardKind::Stat => {
                info.reward = -(mean - c.mean_target).abs().sqrt() - c.w_flicker * (mean - self.prev_mean).abs().sqrt();
            }
            RewardKind::Feat | RewardKind::Pose | RewardKind::Track => {
                self.features_of(frame)?;
                self.matcher.match_cross_checked(&self.cur.descriptors, &self.prev.descriptors, &mut self.matches);
                info.n_detect = self.cur.len();
                match c.kind {
                    RewardKind::Feat => {
                        info.n_inliers = homography_inliers(&self.cur, &self.prev, &self.matches, c.ransac_px)?;
                        info.reward = c.w_detect * info.n_detect as f64 + c.w_match * info.n_inliers as f64;
                    }
                    RewardKind::Track => {
                        info.n_inliers = self.verify(c.epipolar_px)?;
                        info.n_tracks = self.extend_tracks(c.track_frames);
                        info.reward = c.w_track * info.n_tracks as f64;
                    }
                    _ => {
                        // Pose (Stat is the arm above).
                        let k = self.intrinsics.as_ref().expect("checked in new");
                        let gt =
                            gt.ok_or_else(|| Error::invalid("reward", "the pose reward needs ground-truth poses"))?;
                        info.reward = match relative_pose(&self.cur, &self.prev, &self.matches, k)? {
                            Some(rel) => {
                                info.n_inliers = rel.inliers;
                                let (rot, trans) = pose_errors(&rel, gt);
                                info.rot_err = Some(rot);
                                info.trans_err = Some(trans);
                                -c.w_rot * rot.min(c.rot_cap) - c.w_trans * trans
                            }
                            // The paper's flat failure value, plus (when asked) the links a
                            // fundamental matrix verifies: a way back toward a pose.
                            None if c.w_fail_links > 0.0 => {
                                info.n_inliers = self.verify(c.epipolar_px)?;
                                c.pose_failure() + c.w_fail_links * info.n_inliers as f64
                            }
                            None => c.pose_failure(),
                        };
                    }
                }
                std::mem::swap(&mut self.prev, &mut self.cur);
            }
        }
        if let Some(over) = over {
            info.reward -= c.w_over * over.sqrt();
        }
        self.prev_mean = mean;
        Ok(info)
    }
}
