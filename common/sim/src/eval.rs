//! Running one controller over a whole sequence without augmentation: per-frame records, a
//! summary, reaction times after lighting steps, and the keyframe visual odometry of [`vision::vo`]
//! with relative pose error computed as evo does.

use crate::env::{Augment, Env, EnvConfig, Episode, SequenceData};
use crate::reward::{Reward, RewardConfig, RewardKind};
use imaging::control::{Allocation, Controller, Observation};
use imaging::image::Image;
pub use imaging::trajectory::relative_pose_error;
use imaging::trajectory::StampedPose;
use imaging::{Error, Exposure, Result};
use nalgebra::Isometry3;
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;
use vision::features::{homography_inliers, Features, Orb};
use vision::vo::{Vo, STAYS_LOST_FRACTION};

/// Pixels below this normalised level count as under-exposed, above `OVER` as over-exposed.
pub const UNDER: f64 = 0.02;
pub const OVER: f64 = crate::reward::OVER_LEVEL;
/// The VO's own ORB detector (ORB-SLAM's monocular setting is 1000 to 2000 features; fewer
/// pyramid levels than the rewards' 8 keep keypoint positions fine on small frames).
pub const VO_FEATURES: usize = 1000;
pub const VO_LEVELS: usize = 4;
/// Mean intensity within this distance of the target counts as "on target".
pub const ON_TARGET: f64 = 0.1;
/// The seed of OpenCV's per-thread RNG at the start of every evaluation.
pub const OPENCV_SEED: i32 = 0x5eed;
/// Consecutive reference exposures differing by more than this factor mark a lighting step.
pub const STEP_RATIO: f64 = 2.5;
/// Frames before a lighting step whose median mean intensity is a controller's own level.
pub const OWN_LEVEL_FRAMES: usize = 10;

#[derive(Clone, Debug)]
pub struct EvalConfig {
    /// Playback speed, brackets per frame.
    pub speed: usize,
    pub reward: RewardKind,
    /// Initial exposure; default the first bracket's reference exposure.
    pub initial: Option<Exposure>,
    pub allocation: Allocation,
    /// Run the visual odometry check (needs ground truth and intrinsics).
    pub vo: bool,
    /// Frames (by index in the run) to keep as 8-bit thumbnails for image strips.
    pub keep_frames: Vec<usize>,
    /// Side of the stacked network input the controller sees (a policy's input size).
    pub state_size: usize,
    /// Keep every frame as 8-bit, with its timestamp and ground truth, for an outside judge
    /// (`EvalRun::frames`).
    pub keep_all_frames: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            speed: 1,
            reward: RewardKind::Stat,
            initial: None,
            allocation: Allocation::default(),
            vo: true,
            keep_frames: Vec::new(),
            state_size: 84,
            keep_all_frames: false,
        }
    }
}

/// One row of the per-frame CSV.
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    pub frame: usize,
    pub bracket: usize,
    pub exposure: f64,
    pub time_us: f64,
    pub gain_db: f64,
    pub mean_intensity: f64,
    pub under_fraction: f64,
    pub over_fraction: f64,
    pub orb_detections: usize,
    pub inliers: usize,
    pub reward: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct VoSummary {
    pub pairs: usize,
    /// Frame pairs not tracked within one map segment (their motion taken as identity).
    pub lost_pairs: usize,
    /// Times tracking was lost.
    pub losses: usize,
    /// Maps made again after a loss.
    pub relocalisations: usize,
    pub keyframes: usize,
    /// Lost over more than `vo::STAYS_LOST_FRACTION` of the pairs: the paper's failure.
    pub stays_lost: bool,
    pub rpe_trans_rmse: f64,
    pub rpe_trans_max: f64,
    pub rpe_rot_rmse_deg: f64,
    pub rpe_rot_max_deg: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub controller: String,
    pub reward_kind: String,
    pub speed: usize,
    pub frames: usize,
    pub mean_intensity: f64,
    /// Mean over frames of the fraction of pixels under 2% or over 98%.
    pub saturated_fraction: f64,
    pub mean_detections: f64,
    pub mean_inliers: f64,
    pub mean_reward: f64,
    /// Fraction of frames within 0.1 of the 0.5 target, counted from the first such frame.
    pub on_target_fraction: f64,
    /// Controller time per frame (its `next_exposure`), median, ms.
    pub ms_per_frame: f64,
    /// Frames until mean intensity is back within 0.1 of the target after each lighting step
    /// (`null`: never within the run).
    pub reaction_frames: Vec<Option<usize>>,
    /// Frames until mean intensity is back within 20% of the level the controller held before
    /// each lighting step (the median of its last [`OWN_LEVEL_FRAMES`] frames before it; 20% of
    /// mid-grey is the on-target band, 0.1): the reaction of a controller that does not aim at
    /// mid-grey (DRL-pose may aim low, as the paper says). A held exposure gets back to its
    /// level only when the light itself does.
    pub settle_frames: Vec<Option<usize>>,
    pub vo: Option<VoSummary>,
}

/// A frame as a judge sees it: the rendered image at the working size in 8 bits (`Image::to_u8`:
/// the top byte of the 16-bit value), its bracket's timestamp and ground-truth pose.
#[derive(Clone, Debug)]
pub struct JudgedFrame {
    pub image: Image<u8>,
    pub timestamp: f64,
    pub pose: Option<Isometry3<f64>>,
}

pub struct EvalRun {
    pub records: Vec<FrameRecord>,
    /// Every frame when `EvalConfig::keep_all_frames`, else empty.
    pub frames: Vec<JudgedFrame>,
    pub summary: Summary,
    pub thumbnails: Vec<(usize, Image<u8>)>,
    /// Ground truth and VO trajectories over the frames shown (when the VO check ran).
    pub trajectories: Option<(Vec<StampedPose>, Vec<StampedPose>)>,
}

fn exposure_fractions(img: &Image<u16>) -> (f64, f64) {
    (img.fraction_below(UNDER), img.fraction_above(OVER))
}

/// Runs `controller` over the whole of `data` from its first bracket.
pub fn evaluate(data: &Arc<SequenceData>, controller: &mut dyn Controller, cfg: &EvalConfig) -> Result<EvalRun> {
    if cfg.speed == 0 {
        return Err(Error::invalid("speed", "must be at least 1"));
    }
    // OpenCV's random draws (theRNG, one per thread) start from the same state in every run,
    // whichever run went before on this thread: the same input gives the same figures.
    opencv::core::set_rng_seed(OPENCV_SEED).map_err(Error::cv("setRNGSeed"))?;
    let env_cfg = EnvConfig {
        episode_len: usize::MAX,
        augment: Augment::none(),
        reward: RewardConfig::with_kind(cfg.reward),
        state_size: cfg.state_size,
        ..EnvConfig::default()
    };
    let mut env = Env::new(data.clone(), env_cfg, 0)?;
    // ORB detections and homography inliers are reported for every controller. Feature-based
    // rewards compute them already; the stat reward gets a feature measurer beside it. Either
    // way each frame is described once for them. The VO describes it again with its own
    // detector (`VO_FEATURES`, `VO_LEVELS`): the rewards' 500 features over 8 levels are the
    // paper's reward, too coarse in position for tracking.
    let mut measurer = if cfg.reward == RewardKind::Stat {
        Some(Reward::new(RewardConfig::with_kind(RewardKind::Feat), None)?)
    } else {
        None
    };
    let vo_possible = cfg.vo && data.poses.is_some() && data.intrinsics.is_some();
    let initial = cfg.initial.unwrap_or(data.expo_ref[0]);
    env.reset_with(Episode { start: 0, hflip: false, vflip: false, reverse: false, speed: cfg.speed, initial })?;
    controller.reset();
    if let Some(m) = measurer.as_mut() {
        m.begin(env.frame_image())?;
    }
    let mut records = Vec::new();
    let mut thumbnails = Vec::new();
    let mut frames = Vec::new();
    let keep = |env: &Env, frames: &mut Vec<JudgedFrame>| {
        if cfg.keep_all_frames {
            let b = env.frame_index();
            frames.push(JudgedFrame {
                image: env.frame_image().to_u8(),
                timestamp: data.brackets[b].timestamp,
                pose: data.poses.as_ref().map(|p| p[b]),
            });
        }
    };
    let mut times = Vec::new();
    let mut gt_poses = Vec::new();
    let mut vo = match (vo_possible, &data.intrinsics) {
        (true, Some(k)) => {
            Some((Vo::new(*k)?, Orb::with_levels(VO_FEATURES, VO_LEVELS)?, Features::default(), Image::default()))
        }
        _ => None,
    };
    let vo_track = |vo: &mut Option<(Vo, Orb, Features, Image<u8>)>, frame: &Image<u16>| -> Result<()> {
        if let Some((v, orb, feats, u8buf)) = vo.as_mut() {
            frame.to_u8_into(u8buf);
            orb.detect(u8buf, feats)?;
            v.track(feats)?;
        }
        Ok(())
    };
    let record = |env: &Env, idx: usize, reward: f64, det: usize, inl: usize, records: &mut Vec<FrameRecord>| {
        let img = env.frame_image();
        let (under, over) = exposure_fractions(img);
        let (t, g) = cfg.allocation.split(env.exposure());
        records.push(FrameRecord {
            frame: idx,
            bracket: env.frame_index(),
            exposure: env.exposure().0,
            time_us: t,
            gain_db: g,
            mean_intensity: img.mean_normalised(),
            under_fraction: under,
            over_fraction: over,
            orb_detections: det,
            inliers: inl,
            reward,
        });
    };
    record(&env, 0, 0.0, 0, 0, &mut records);
    keep(&env, &mut frames);
    let stamp = |b: usize| data.brackets[b].timestamp;
    if let (Some(_), Some(poses)) = (&vo, &data.poses) {
        gt_poses.push(StampedPose { timestamp: stamp(0), pose: poses[0] });
        vo_track(&mut vo, env.frame_image())?;
    }
    if cfg.keep_frames.contains(&0) {
        thumbnails.push((0, env.frame_image().to_u8()));
    }
    let mut idx = 0;
    loop {
        let t0 = Instant::now();
        let obs = Observation { frame: env.frame_image(), stack: env.state(), bracket: Some(env.bracket()) };
        let e = controller.next_exposure(&obs, env.exposure());
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        let e = if e.is_valid() { e } else { env.exposure() };
        let step = env.step_to(e)?;
        idx += 1;
        let measured = measurer.as_mut().map(|m| m.step(env.frame_image(), None)).transpose()?;
        let source = measurer.as_ref().unwrap_or(env.reward_state());
        let (cur, prev, matches) = source.last();
        let inl = match (cfg.reward, measured) {
            (RewardKind::Stat, Some(m)) => m.n_inliers,
            // The pose reward's own count is cheirality; the column is homography inliers.
            (RewardKind::Pose, _) => homography_inliers(cur, prev, matches, RewardConfig::default().ransac_px)?,
            _ => step.info.n_inliers,
        };
        record(&env, idx, step.reward, cur.len(), inl, &mut records);
        keep(&env, &mut frames);
        if let (Some(_), Some(poses)) = (&vo, data.poses.as_ref()) {
            vo_track(&mut vo, env.frame_image())?;
            let b = env.frame_index();
            gt_poses.push(StampedPose { timestamp: stamp(b), pose: poses[b] });
        }
        if cfg.keep_frames.contains(&idx) {
            thumbnails.push((idx, env.frame_image().to_u8()));
        }
        if step.done {
            break;
        }
    }
    let n = records.len() as f64;
    let avg = |f: &dyn Fn(&FrameRecord) -> f64| records.iter().map(f).sum::<f64>() / n;
    times.sort_by(f64::total_cmp);
    let first_on = records.iter().position(|r| (r.mean_intensity - 0.5).abs() <= ON_TARGET);
    let on_target_fraction = match first_on {
        Some(f) => {
            records[f..].iter().filter(|r| (r.mean_intensity - 0.5).abs() <= ON_TARGET).count() as f64
                / (records.len() - f) as f64
        }
        None => 0.0,
    };
    let mut reaction_frames = Vec::new();
    let mut settle_frames = Vec::new();
    for w in 1..records.len() {
        let (a, b) = (data.expo_ref[records[w - 1].bracket].0, data.expo_ref[records[w].bracket].0);
        if a.max(b) / a.min(b) > STEP_RATIO {
            reaction_frames.push(records[w..].iter().position(|r| (r.mean_intensity - 0.5).abs() <= ON_TARGET));
            let mut before: Vec<f64> =
                records[w.saturating_sub(OWN_LEVEL_FRAMES)..w].iter().map(|r| r.mean_intensity).collect();
            before.sort_by(f64::total_cmp);
            let level = before[before.len() / 2];
            // The on-target band scaled to the level: ±0.1 at mid-grey is ±20% of it.
            let band = ON_TARGET * level / 0.5;
            settle_frames.push(records[w..].iter().position(|r| (r.mean_intensity - level).abs() <= band));
        }
    }
    let g: Vec<Isometry3<f64>> = gt_poses.iter().map(|p| p.pose).collect();
    let vo = vo.map(|v| v.0);
    let vo_poses: Vec<StampedPose> = match &vo {
        Some(v) => gt_poses
            .iter()
            .zip(v.trajectory(&g))
            .map(|(s, pose)| StampedPose { timestamp: s.timestamp, pose })
            .collect(),
        None => Vec::new(),
    };
    let vo_summary = vo.as_ref().map(|v| {
        let e: Vec<_> = vo_poses.iter().map(|p| p.pose).collect();
        let (tr, tm, rr, rm) = relative_pose_error(&g, &e);
        let stats = v.stats();
        let pairs = g.len().saturating_sub(1);
        let lost_pairs = pairs - v.tracked_pairs().min(pairs);
        VoSummary {
            pairs,
            lost_pairs,
            losses: stats.losses,
            relocalisations: stats.relocalisations,
            keyframes: stats.keyframes,
            stays_lost: lost_pairs as f64 > STAYS_LOST_FRACTION * pairs as f64,
            rpe_trans_rmse: tr,
            rpe_trans_max: tm,
            rpe_rot_rmse_deg: rr,
            rpe_rot_max_deg: rm,
        }
    });
    let summary = Summary {
        controller: controller.name(),
        reward_kind: cfg.reward.name().into(),
        speed: cfg.speed,
        frames: records.len(),
        mean_intensity: avg(&|r| r.mean_intensity),
        saturated_fraction: avg(&|r| r.under_fraction + r.over_fraction),
        mean_detections: avg(&|r| r.orb_detections as f64),
        mean_inliers: avg(&|r| r.inliers as f64),
        // The first frame has no predecessor, hence no reward.
        mean_reward: records[1..].iter().map(|r| r.reward).sum::<f64>() / (records.len() - 1).max(1) as f64,
        on_target_fraction,
        ms_per_frame: times.get(times.len() / 2).copied().unwrap_or(0.0),
        reaction_frames,
        settle_frames,
        vo: vo_summary,
    };
    let trajectories = vo.map(|_| (gt_poses, vo_poses));
    Ok(EvalRun { records, frames, summary, thumbnails, trajectories })
}
