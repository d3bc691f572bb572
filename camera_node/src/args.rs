//! The camera node's command line (`Args`), turned once into the run's [`Plan`]
//! (`Args::plan`): every flag read and checked here, before anything opens; the loop reads the
//! plan alone.

use crate::collect::CollectSpec;
use crate::plan::{BurstPlan, CollectPlan, Plan, SourcePlan, StagePlan, UploadPlan, WeightsPlan};
use crate::sinks::SinkPlan;
use crate::source::{CameraOpts, CameraSpec, MAX_LATENCY_FRAMES};
use crate::weights::InferenceMode;
use imaging::registry::ControllerSpec;
use node::BusArgs;
use std::path::PathBuf;

#[derive(clap::Parser, Debug, Clone)]
#[command(name = "camera_node", version, about = "Live exposure control of a GenICam or simulated camera")]
pub struct Args {
    /// aravis (the first camera found), aravis:ID, or sim:SEQ_DIR (a bracketed sequence).
    #[arg(long, default_value = "aravis")]
    pub camera: String,
    /// The controller (`--help` lists them; `topic` follows the weights topic, Built-in until
    /// valid weights arrive)
    #[arg(long, default_value = "builtin", long_help = imaging::registry::help_text("The controller, one of:"))]
    pub controller: ControllerSpec,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// One row per frame: frame, exposure_us, gain_db, mean_intensity, under, over, latency_ms,
    /// policy_version, skipped.
    #[arg(long)]
    pub telemetry_csv: Option<PathBuf>,
    /// Frame rate (the simulated camera's, or asked of a real one that has the feature).
    #[arg(long, value_parser = parse_fps)]
    pub fps: Option<f64>,
    /// Longest exposure time the allocation may use, µs (default 20 000, or the camera's limit).
    #[arg(long)]
    pub max_exposure_us: Option<f64>,
    /// Highest gain the allocation may use, dB (default 24, or the camera's limit).
    #[arg(long)]
    pub max_gain_db: Option<f64>,
    /// Record the controlled stream as a sequence (cam0.txt, cam0/%08d.png) in this folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Capture brackets instead of controlling: cycle the paper's 5 exposures (50 µs to 20 ms)
    /// and write a dataset in the paper's layout to this folder (with --frames brackets x 5).
    #[arg(long, conflicts_with = "record")]
    pub bracket: Option<PathBuf>,
    /// Publish the network's view (the 84x84 frame, 8-bit) on `<prefix>/preview/<name>` every
    /// this many frames (0: never).
    #[arg(long, default_value_t = 0)]
    pub preview_every: u64,
    /// Publish every frame at full resolution, Mono8 or Mono16 as acquired, with its exposure,
    /// gain, timestamps and policy version, on `<prefix>/image/<name>` (`expo record` takes it).
    #[arg(long)]
    pub publish: bool,
    /// Publish every Nth frame only (implies --publish; 1 by default).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub publish_every: Option<u64>,
    /// Publish frames to ROS 2 nodes on rmw_zenoh (`sensor_msgs/msg/Image`, and
    /// `sensor_msgs/msg/CameraInfo` with --camera-info): connect to the ROS system's Zenoh
    /// router (`--connect tcp/HOST:7447`).
    #[arg(long)]
    pub ros2: bool,
    /// ROS domain id (`ROS_DOMAIN_ID` of the ROS side).
    #[arg(long, default_value_t = 0)]
    pub ros_domain: u32,
    /// ROS topic of the frames (camera info goes on the sibling `camera_info`).
    #[arg(long, default_value = "/camera/image_raw")]
    pub ros_topic: String,
    /// Intrinsics (`camera.txt`: `fx fy cx cy width height`), published as CameraInfo and
    /// recorded.
    #[arg(long)]
    pub camera_info: Option<PathBuf>,
    /// `header.frame_id` of the ROS messages.
    #[arg(long, default_value = "camera", value_parser = parse_frame_id)]
    pub frame_id: String,
    /// Record every controlled frame and its telemetry as MCAP (ROS 2 profile: Foxglove opens
    /// it, `ros2 bag play` plays it), topics under the --ros-topic's namespace.
    #[arg(long)]
    pub record_mcap: Option<PathBuf>,
    /// Frames from an exposure command to the first frame taken with it; measured at start-up
    /// when not given (a few frames at two exposures).
    #[arg(long, value_parser = clap::value_parser!(u64).range(0..=MAX_LATENCY_FRAMES))]
    pub command_latency: Option<u64>,
    /// The bus (`--connect` the learner's endpoint for `topic`; `--name` defaults to `camera`).
    #[command(flatten)]
    pub bus: BusArgs,
    /// How a policy computes its action: `fast` (the policy runtime, no libtorch; the SIMD
    /// kernel from `EXPO_SIMD`, else the best this CPU runs) or `exact` (libtorch, float32 as
    /// trained; needs the default `exact` feature).
    #[arg(long, value_enum, default_value_t = InferenceMode::Fast)]
    pub inference: InferenceMode,
    /// Take weights from the topic without checking who signed them (anyone who can reach the
    /// bus then steers this camera). Without it, `--controller topic` needs `--trust`.
    #[arg(long)]
    pub insecure_accept_any_weights: bool,
    /// Pull the learner's weights a piece at a time instead of subscribing to their broadcast:
    /// for a robot on a slow link (Wi-Fi) behind a router, which forwards a broadcast to its
    /// subscribers in turn, so one slow subscriber would hold it back for all (and the learner
    /// with it). The newest version is asked for every half second.
    #[arg(long)]
    pub weights_pull: bool,
    /// GigE Vision stream packet size, bytes (default: the largest the link carries, negotiated
    /// with the camera; 9000 needs jumbo frames on every hop).
    #[arg(long, value_parser = clap::value_parser!(u32).range(576..=65_000))]
    pub packet_size: Option<u32>,
    /// Collect training data for the learner while controlling: `burst:K,every:T` (K
    /// consecutive brackets of the paper's five exposures every T seconds, the controller
    /// paused meanwhile) or `burst:K,on-change[:F]` (when the scene's brightness moved by more
    /// than a factor F, 2 by default, since the last burst; with `,every:T` at most one per T
    /// seconds), or `burst:K,continuous` (one burst after the other: a second camera that only
    /// brackets, as in the paper's rig). Needs --spool; frames of a burst are marked
    /// `collecting` (see docs/loop.md).
    #[arg(long, requires = "spool", conflicts_with = "bracket")]
    pub collect: Option<CollectSpec>,
    /// The camera's response curve (pcalib.txt, or a g_func crf.yaml as `expo crf calibrate`
    /// writes it), written beside every collected sequence; a `sim:DIR` camera's default is
    /// its sequence's own.
    #[arg(long)]
    pub response: Option<PathBuf>,
    /// The robot's bounded spool of collected sequences (kept across restarts; uploaded
    /// oldest first with --robot-key).
    #[arg(long)]
    pub spool: Option<PathBuf>,
    /// The spool's limit, MB: past it the oldest sequences are dropped (and counted).
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u64).range(1..))]
    pub spool_mb: u64,
    /// Upload the spool's sequences to the dataset store (`expo dataset serve`), signed with
    /// this robot's secret key (`expo keys generate --name ROBOT`; the store trusts ROBOT.pub,
    /// and this node's --name must be ROBOT).
    #[arg(long, requires = "spool")]
    pub robot_key: Option<PathBuf>,
    /// The dataset store's public key (`expo keys generate --name store`; the store runs with
    /// its secret half): the uploader takes an answer only when the store signed it for that
    /// very request, so no other peer can make the robot drop what it collected. Needed with
    /// --robot-key.
    #[arg(long, value_name = "STORE.pub")]
    pub store_key: Option<PathBuf>,
    /// The upload's pace, kbit/s: what the frames stream and control keep of a robot's link
    /// (5000 leaves three quarters of a 20 Mbit/s link; 0: unpaced).
    #[arg(long, default_value_t = 5000.0, value_parser = parse_non_negative)]
    pub upload_kbps: f64,
    /// At the end of a run (--frames), wait this many seconds at most for the spool's
    /// uploads to finish.
    #[arg(long, default_value_t = 0.0, value_parser = parse_non_negative)]
    pub upload_wait_s: f64,
    /// Frame size of the simulated camera.
    #[arg(long, default_value = "512x384", value_parser = |s: &str| imaging::image::parse_size(s, 16))]
    pub sim_size: (usize, usize),
}

fn parse_frame_id(s: &str) -> Result<String, String> {
    if s.is_empty() || s.len() > 128 || !s.chars().all(|c| c.is_ascii_graphic()) {
        return Err(format!("`{s}`: 1 to 128 printable characters, no spaces"));
    }
    Ok(s.to_string())
}

fn parse_non_negative(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("`{s}`: zero or more"));
    }
    Ok(v)
}

fn parse_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number"))?;
    node::cluster::check_fps("--fps", v).map_err(|e| e.message())?;
    Ok(v)
}

impl Args {
    /// The run this command line asks for, checked: the camera named, the collection's response
    /// curve found, the upload's two keys both given. Nothing is opened or read yet.
    pub fn plan(&self) -> anyhow::Result<Plan> {
        let camera: CameraSpec = self.camera.parse()?;
        let stage = match self.bracket {
            Some(_) => StagePlan::Capture,
            None => StagePlan::Control {
                controller: self.controller.clone(),
                inference: self.inference,
                weights: (self.controller == ControllerSpec::Topic).then_some(WeightsPlan {
                    pull: self.weights_pull,
                    insecure_accept_any: self.insecure_accept_any_weights,
                }),
            },
        };
        let collect = match &self.spool {
            Some(dir) => Some(CollectPlan {
                spool: dir.clone(),
                spool_bytes: self.spool_mb.saturating_mul(1_000_000),
                bursts: match &self.collect {
                    Some(spec) => Some(BurstPlan { spec: spec.clone(), response: self.response_for(&camera)? }),
                    None => None,
                },
                upload: match (&self.robot_key, &self.store_key) {
                    (Some(key), Some(store_key)) => Some(UploadPlan {
                        key: key.clone(),
                        store_key: store_key.clone(),
                        kbps: self.upload_kbps,
                        wait_s: self.upload_wait_s,
                    }),
                    (Some(_), None) => anyhow::bail!(
                        "--robot-key: the dataset store's public key is needed too (--store-key STORE.pub), so \
                         that only the store's answers count; {}",
                        ::collect::MAKE_STORE_KEY
                    ),
                    (None, _) => None,
                },
            }),
            None => None,
        };
        let capture = matches!(stage, StagePlan::Capture);
        Ok(Plan {
            name: self.bus.name_or("camera")?,
            source: SourcePlan {
                camera,
                opts: CameraOpts { fps: self.fps, packet_size: self.packet_size, sim_size: self.sim_size },
                command_latency: self.command_latency,
                max_exposure_us: self.max_exposure_us,
                max_gain_db: self.max_gain_db,
            },
            stage,
            collect,
            sinks: self.sink_plan(),
            frames: self.frames.map(|n| if capture { n * 5 } else { n }),
        })
    }

    /// `--collect`'s response curve: `--response`, else a simulated camera's sequence's own.
    fn response_for(&self, camera: &CameraSpec) -> anyhow::Result<PathBuf> {
        match (&self.response, camera) {
            (Some(r), _) => Ok(r.clone()),
            (None, CameraSpec::Sim(dir)) => imaging::Response::find_beside(dir).ok_or_else(|| {
                anyhow::anyhow!("--collect: {} has no response curve; give --response FILE", dir.display())
            }),
            (None, _) => anyhow::bail!(
                "--collect: give the camera's response curve with --response FILE (pcalib.txt, or the \
                 crf.yaml `expo crf calibrate` writes): the simulator re-exposes collected frames through it"
            ),
        }
    }

    /// The sinks' part of the arguments.
    pub fn sink_plan(&self) -> SinkPlan {
        SinkPlan {
            record: self.record.clone(),
            bracket: self.bracket.clone(),
            camera_info: self.camera_info.clone(),
            record_mcap: self.record_mcap.clone(),
            telemetry_csv: self.telemetry_csv.clone(),
            publish: self.publish,
            publish_every: self.publish_every,
            ros2: self.ros2,
            ros_domain: self.ros_domain,
            ros_topic: self.ros_topic.clone(),
            frame_id: self.frame_id.clone(),
            preview_every: self.preview_every,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn plan(argv: &[&str]) -> anyhow::Result<Plan> {
        Args::try_parse_from(std::iter::once("camera_node").chain(argv.iter().copied())).unwrap().plan()
    }

    #[test]
    fn a_capture_runs_five_frames_a_bracket_and_follows_no_weights() {
        let p = plan(&["--bracket", "/tmp/b", "--frames", "3", "--controller", "topic"]).unwrap();
        assert!(matches!(p.stage, StagePlan::Capture));
        assert_eq!(p.frames, Some(15), "3 brackets of the paper's five exposures");
        assert_eq!(p.stage.weights(), None, "a capture follows no topic");
        assert_eq!(p.sinks.bracket.as_deref(), Some(std::path::Path::new("/tmp/b")));
        assert_eq!(p.name, "camera");
    }

    #[test]
    fn control_by_the_topic_carries_how_its_weights_are_followed() {
        let p = plan(&["--controller", "topic", "--weights-pull", "--frames", "4"]).unwrap();
        assert_eq!(p.frames, Some(4));
        assert_eq!(p.stage.weights(), Some(WeightsPlan { pull: true, insecure_accept_any: false }));
        let p = plan(&["--controller", "kim"]).unwrap();
        assert_eq!(p.stage.weights(), None, "a classical controller follows nothing");
        assert_eq!(p.frames, None);
        assert!(p.collect.is_none(), "no spool, nothing collected");
    }

    #[test]
    fn the_collections_plan_is_checked_before_anything_opens() {
        // An upload without the store's key: refused, naming the flag that is missing.
        let e = plan(&["--spool", "/tmp/s", "--robot-key", "/tmp/r.key"]).unwrap_err().to_string();
        assert!(e.contains("--store-key"), "{e}");
        // Bursts from a real camera without its response curve.
        let e = plan(&["--spool", "/tmp/s", "--collect", "burst:2,every:5"]).unwrap_err().to_string();
        assert!(e.contains("--response"), "{e}");
        // A simulated camera whose sequence has none.
        let d = tempfile::tempdir().unwrap();
        let sim = format!("sim:{}", d.path().display());
        let e = plan(&["--camera", &sim, "--spool", "/tmp/s", "--collect", "burst:2,every:5"]).unwrap_err();
        assert!(e.to_string().contains("no response curve"), "{e}");
        // Given, the plan holds it; the spool's limit in bytes.
        let p =
            plan(&["--spool", "/tmp/s", "--spool-mb", "3", "--collect", "burst:2,continuous", "--response", "/r.txt"])
                .unwrap();
        let c = p.collect.unwrap();
        assert_eq!(c.spool_bytes, 3_000_000);
        assert_eq!(c.bursts.unwrap().response, PathBuf::from("/r.txt"));
        assert!(c.upload.is_none());
    }

    #[test]
    fn an_unknown_camera_is_refused_naming_the_flag() {
        let e = plan(&["--camera", "usb:3"]).unwrap_err().to_string();
        assert!(e.contains("--camera") && e.contains("usb:3"), "{e}");
    }
}
