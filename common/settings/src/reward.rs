//! The reward's kind and weights (the paper's three rewards and expo's tracking reward;
//! `sim::reward` computes them).

use imaging::{Error, Result};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    Stat,
    Feat,
    Pose,
    /// Features tracked, geometrically verified, through the last `track_frames` frames (not
    /// the paper's: what a VO's tracking needs, without ground truth).
    Track,
}

impl RewardKind {
    pub fn name(self) -> &'static str {
        match self {
            RewardKind::Stat => "stat",
            RewardKind::Feat => "feat",
            RewardKind::Pose => "pose",
            RewardKind::Track => "track",
        }
    }
    /// Whether the reward needs ORB features of every frame.
    pub fn needs_features(self) -> bool {
        self != RewardKind::Stat
    }
}

/// The level above which a pixel counts as burnt out (the evaluation's over-exposed level).
pub const OVER_LEVEL: f64 = 0.98;

/// Reward weights; the defaults are the paper's.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    pub kind: RewardKind,
    /// Target mean intensity, in [0, 1].
    pub mean_target: f64,
    /// Weight of the flicker term (stat).
    pub w_flicker: f64,
    /// Reward per ORB detection and per homography inlier (feat).
    pub w_detect: f64,
    pub w_match: f64,
    /// ORB features per frame.
    pub orb_features: usize,
    /// RANSAC reprojection threshold, pixels.
    pub ransac_px: f64,
    /// Weights of rotation error (radians, capped) and translation-direction error (pose).
    pub w_rot: f64,
    pub w_trans: f64,
    pub rot_cap: f64,
    /// Weight of the over-exposure term (any kind; 0 is the paper's reward).
    pub w_over: f64,
    /// Reward per feature tracked through the last `track_frames` frames (track).
    pub w_track: f64,
    /// Frames a feature must have been tracked through to count (track; at least 2).
    pub track_frames: usize,
    /// Distance from its epipolar line within which a match is verified, pixels (track, and
    /// pose's `w_fail_links`).
    pub epipolar_px: f64,
    /// Pose: where no pose is recovered, the failure value plus this per match with the previous
    /// frame that a fundamental matrix verifies (0, the paper's: a flat failure value); at most
    /// `pose_failure() + w_fail_links * orb_features`.
    pub w_fail_links: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            kind: RewardKind::Stat,
            mean_target: 0.5,
            w_flicker: 0.2,
            w_detect: 0.005,
            w_match: 0.005,
            orb_features: 500,
            ransac_px: 3.0,
            w_rot: 10.0,
            w_trans: 1.0,
            rot_cap: 1.0,
            w_over: 0.0,
            w_track: 0.02,
            track_frames: 3,
            epipolar_px: 2.0,
            w_fail_links: 0.0,
        }
    }
}

impl RewardConfig {
    pub fn with_kind(kind: RewardKind) -> Self {
        RewardConfig { kind, ..Default::default() }
    }
    /// Checks the weights a config file set: finite, the target and the over-exposure weight in
    /// range, so that no reward is NaN and none rewards burnt-out pixels.
    pub fn validate(&self) -> Result<()> {
        let weights = [
            ("w_flicker", self.w_flicker),
            ("w_detect", self.w_detect),
            ("w_match", self.w_match),
            ("ransac_px", self.ransac_px),
            ("w_rot", self.w_rot),
            ("w_trans", self.w_trans),
            ("rot_cap", self.rot_cap),
            ("w_over", self.w_over),
            ("w_track", self.w_track),
            ("epipolar_px", self.epipolar_px),
            ("w_fail_links", self.w_fail_links),
        ];
        for (name, v) in weights {
            if !v.is_finite() {
                return Err(Error::invalid(&format!("reward.{name}"), format!("{v} is not a finite number")));
            }
        }
        if !(0.0..=1.0).contains(&self.mean_target) {
            return Err(Error::invalid("reward.mean_target", format!("{} is not in [0, 1]", self.mean_target)));
        }
        if self.w_over < 0.0 {
            return Err(Error::invalid(
                "reward.w_over",
                format!("{} would reward burnt-out pixels; use 0 (the paper's reward) or more", self.w_over),
            ));
        }
        if self.track_frames < 2 {
            return Err(Error::invalid(
                "reward.track_frames",
                format!("{} frames make no track: a track links at least 2", self.track_frames),
            ));
        }
        if self.w_fail_links < 0.0 {
            return Err(Error::invalid(
                "reward.w_fail_links",
                format!("{} would pay less for a frame that keeps features", self.w_fail_links),
            ));
        }
        if self.epipolar_px <= 0.0 {
            return Err(Error::invalid("reward.epipolar_px", format!("{} px verifies nothing", self.epipolar_px)));
        }
        Ok(())
    }
    /// The pose reward when no relative pose can be recovered.
    pub fn pose_failure(&self) -> f64 {
        -(self.w_rot * self.rot_cap + 2.0 * self.w_trans)
    }
}
