//! The camera node as a ROS 2 camera driver, checked by decoders nobody here wrote: a Python
//! subscriber on PyPI's eclipse-zenoh taking rmw_zenoh's samples and rosbags decoding their
//! CDR (tests/py/ros2_listen.py), and PyPI's mcap with mcap-ros2-support reading the MCAP
//! recording from the schemas inside it (tests/py/mcap_read.py).

use crate::fixture;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("py").join(name)
}

fn sim_args(csv: &Path) -> camera_node::Args {
    use clap::Parser;
    let cam = format!("sim:{}", fixture::hallway().display());
    let csv = csv.display().to_string();
    camera_node::Args::try_parse_from([
        "camera_node",
        "--camera",
        &cam,
        "--controller",
        "builtin",
        "--sim-size",
        "160x120",
        "--fps",
        "30",
        "--telemetry-csv",
        &csv,
    ])
    .unwrap()
}

fn field<'a>(v: &'a serde_json::Value, k: &str) -> &'a serde_json::Value {
    v.get(k).unwrap_or_else(|| panic!("no `{k}` in {v}"))
}

#[test]
fn ros2_nodes_and_mcap_readers_take_the_camera_nodes_frames() {
    let d = fixture::tempdir();
    let ep = bus::free_loopback_endpoint().unwrap();
    let mut py = Command::new(fixture::ros_python())
        .arg(script("ros2_listen.py"))
        .args([ep.as_str(), "0", "/cam0/image_raw", "20", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("the ROS checkers' Python (scripts/setup.sh)");
    let mut lines = std::io::BufReader::new(py.stdout.take().unwrap()).lines();
    assert_eq!(lines.next().unwrap().unwrap(), "ready");
    // Intrinsics calibrated at twice the frame size: published scaled to the frames.
    let info = d.path().join("camera.txt");
    std::fs::write(&info, "400 420 160 120 320 240\n").unwrap();
    let mcap = d.path().join("rec.mcap");
    let csv = d.path().join("t.csv");
    let mut a = sim_args(&csv);
    a.bus.connect = vec![ep];
    a.bus.name = Some("cam0".into());
    a.ros2 = true;
    a.ros_topic = "/cam0/image_raw".into();
    a.camera_info = Some(info);
    a.frame_id = "cam0_optical".into();
    a.record_mcap = Some(mcap.clone());
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let node = std::thread::spawn(move || camera_node::run(a, st));
    // The listener prints once it has its frames and has read the ROS graph (the node still up).
    let got: serde_json::Value = serde_json::from_str(&lines.next().expect("the listener's report").unwrap()).unwrap();
    stop.store(true, Ordering::Relaxed);
    let s = node.join().unwrap().unwrap();
    let _ = py.wait();
    assert_eq!(field(&got, "errors").as_array().unwrap().len(), 0, "{}", field(&got, "errors"));

    // The frames, as a ROS 2 node on rmw_zenoh decodes them.
    let images = field(&got, "images").as_array().unwrap();
    assert!(images.len() >= 20, "{} frames", images.len());
    let hash = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47";
    for m in images {
        assert_eq!(
            field(m, "key").as_str().unwrap(),
            format!("0/cam0/image_raw/sensor_msgs::msg::dds_::Image_/{hash}")
        );
        assert_eq!(
            (field(m, "width"), field(m, "height"), field(m, "step"), field(m, "len")),
            (&160.into(), &120.into(), &320.into(), &(320 * 120).into())
        );
        assert_eq!((field(m, "encoding"), field(m, "frame_id")), (&"mono16".into(), &"cam0_optical".into()));
        assert_eq!(field(m, "is_bigendian").as_u64(), Some(0));
        let att = field(m, "attachment");
        assert_eq!(field(att, "source_timestamp"), field(m, "stamp_ns"), "the attachment's stamp is the header's");
        assert!(field(m, "stamp_ns").as_u64().unwrap() > 1_700_000_000_000_000_000);
    }
    // rmw_zenoh's sequence numbers: from the publisher, one apart; one GID throughout.
    let seqs: Vec<i64> = images.iter().map(|m| field(field(m, "attachment"), "sequence").as_i64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    let gids: Vec<&str> = images.iter().map(|m| field(field(m, "attachment"), "gid").as_str().unwrap()).collect();
    assert!(gids.iter().all(|g| *g == gids[0] && g.len() == 32));
    // CameraInfo beside it, scaled from 320x240 to the 160x120 frames.
    let infos = field(&got, "infos").as_array().unwrap();
    assert!(!infos.is_empty(), "no camera_info");
    let i = &infos[0];
    assert_eq!((field(i, "width"), field(i, "height")), (&160.into(), &120.into()));
    assert_eq!(field(i, "k"), &serde_json::json!([200.0, 0.0, 80.0, 0.0, 210.0, 60.0, 0.0, 0.0, 1.0]));
    assert_eq!(field(i, "distortion_model"), "plumb_bob");
    assert_ne!(field(field(i, "attachment"), "gid").as_str().unwrap(), gids[0], "each publisher its own GID");
    // The graph: the node and its two publishers, as `ros2 node list` / `topic list` read it.
    let tokens: Vec<&str> = field(&got, "tokens").as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    assert!(tokens.iter().any(|t| t.starts_with("@ros2_lv/0/") && t.ends_with("/0/0/NN/%/%/expo_cam0")), "{tokens:?}");
    let mp = format!("/MP/%/%/expo_cam0/%cam0%image_raw/sensor_msgs::msg::dds_::Image_/{hash}/::,10:,:,:,,");
    assert!(tokens.iter().any(|t| t.ends_with(&mp)), "no image publisher token in {tokens:?}");
    assert!(tokens
        .iter()
        .any(|t| t.contains("/MP/%/%/expo_cam0/%cam0%camera_info/sensor_msgs::msg::dds_::CameraInfo_/")));

    // The recording, as Foxglove's Python tools read it: every controlled frame, its telemetry.
    let out = Command::new(fixture::ros_python()).arg(script("mcap_read.py")).arg(&mcap).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rec: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(field(&rec, "profile"), "ros2");
    let mut topics: Vec<(String, String, String)> = field(&rec, "channels")
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!((field(c, "message_encoding"), field(c, "schema_encoding")), (&"cdr".into(), &"ros2msg".into()));
            assert!(field(c, "qos").as_str().unwrap().contains("reliability: 1"), "rosbag2's QoS profile");
            let s = |k| field(c, k).as_str().unwrap().to_string();
            (s("topic"), s("schema"), String::new())
        })
        .collect();
    topics.sort();
    assert_eq!(
        topics.iter().map(|t| (t.0.as_str(), t.1.as_str())).collect::<Vec<_>>(),
        [
            ("/cam0/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("/cam0/expo_telemetry", "expo_msgs/msg/FrameTelemetry"),
            ("/cam0/image_raw", "sensor_msgs/msg/Image"),
        ]
    );
    let recorded = field(&rec, "images").as_array().unwrap();
    let telemetry = field(&rec, "telemetry").as_array().unwrap();
    assert_eq!(recorded.len() as u64, s.frames, "every controlled frame recorded");
    assert_eq!(telemetry.len(), recorded.len());
    assert_eq!(field(&rec, "message_count").as_u64().unwrap(), 3 * s.frames);
    // The same frames both ways: what ROS 2 received is what was recorded, stamp for stamp.
    for m in images {
        let r = recorded.iter().find(|r| field(r, "stamp_ns") == field(m, "stamp_ns")).expect("recorded");
        assert_eq!((field(r, "sum"), field(r, "head")), (field(m, "sum"), field(m, "head")));
        assert_eq!(field(r, "log_time"), field(m, "stamp_ns"));
    }
    // The telemetry names each frame's exposure as the node's own telemetry does.
    let rows = std::fs::read_to_string(&csv).unwrap();
    for t in telemetry {
        let frame = field(t, "frame").as_u64().unwrap();
        let row = rows.lines().skip(1).find(|l| l.split(',').next() == Some(&frame.to_string())).expect("row");
        let us: f64 = row.split(',').nth(1).unwrap().parse().unwrap();
        // (serde_json reads floats to within an ulp or so, not bit for bit.)
        assert!((field(t, "exposure_us").as_f64().unwrap() - us).abs() <= 1e-9 * us, "frame {frame}");
        assert_eq!(field(t, "from_chunk_data").as_bool(), Some(true), "the simulated camera stamps its own settings");
        // Built-in steers: mcap-ros2-support reads `has_policy` false, so no version.
        assert!(field(t, "policy_version").is_null(), "frame {frame}: {t}");
    }
}

#[test]
fn expo_record_takes_a_cameras_frames_from_the_bus_to_mcap_and_to_a_sequence() {
    let d = fixture::tempdir();
    let ep = bus::free_loopback_endpoint().unwrap();
    let csv = d.path().join("t.csv");
    let mut a = sim_args(&csv);
    a.bus.listen = vec![ep.clone()];
    a.bus.prefix = Some("t-rec".into());
    a.bus.name = Some("cam0".into());
    a.publish = true;
    a.frames = Some(1_000_000);
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let node = std::thread::spawn(move || camera_node::run(a, st));
    let rec = |out: PathBuf| {
        let args = launch::record::RecordArgs {
            from: "t-rec/image/cam0".into(),
            out,
            connect: vec![ep.clone()],
            zenoh_config: None,
            frames: Some(30),
            seconds: Some(60.0),
        };
        std::thread::spawn(move || {
            let bus = bus::Bus::open(&bus::BusConfig {
                prefix: "t-rec".into(),
                connect: args.connect.clone(),
                ..Default::default()
            })
            .unwrap();
            launch::record::record_on(&bus, &args, &AtomicBool::new(false))
        })
    };
    let (mcap, folder) = (d.path().join("cam0.mcap"), d.path().join("seq"));
    let (h1, h2) = (rec(mcap.clone()), rec(folder.clone()));
    let (s1, s2) = (h1.join().unwrap().unwrap(), h2.join().unwrap().unwrap());
    stop.store(true, Ordering::Relaxed);
    node.join().unwrap().unwrap();
    assert_eq!((s1.frames, s2.frames, s1.invalid, s2.other_cameras), (30, 30, 0, 0));
    // The folder is a sequence in the paper's layout, each frame at the exposure the camera
    // node's telemetry gives for it.
    let rows = std::fs::read_to_string(folder.join("cam0.txt")).unwrap();
    let exposures: Vec<f64> = rows.lines().map(|l| l.split(' ').nth(2).unwrap().parse().unwrap()).collect();
    assert_eq!(exposures.len(), 30);
    let telemetry = std::fs::read_to_string(&csv).unwrap();
    let by_frame: Vec<f64> = telemetry.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    let pos = by_frame.iter().position(|&e| (e - exposures[0]).abs() < 1e-3).expect("the first recorded frame");
    for (k, e) in exposures.iter().enumerate() {
        assert!((e - by_frame[pos + k]).abs() < 1e-3, "frame {k}: {e} recorded, {} in telemetry", by_frame[pos + k]);
    }
    let img: imaging::Image<u16> = imaging::imageio::read_u16(&folder.join("cam0/00000029.png")).unwrap();
    assert_eq!((img.width, img.height), (160, 120));
    // The MCAP file, read by Foxglove's Python tools.
    let out = Command::new(fixture::ros_python()).arg(script("mcap_read.py")).arg(&mcap).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let images = field(&v, "images").as_array().unwrap();
    assert_eq!(images.len(), 30);
    assert!(images.iter().all(|m| field(m, "topic") == "/cam0/image_raw" && field(m, "encoding") == "mono16"));
    assert_eq!(field(&v, "telemetry").as_array().unwrap().len(), 30);
    // Bad arguments are named.
    let bus = bus::Bus::memory(&bus::MemoryHub::new());
    let bad = launch::record::RecordArgs {
        from: "t-rec/metrics/cam0".into(),
        out: d.path().join("x.mcap"),
        connect: vec![],
        zenoh_config: None,
        frames: Some(1),
        seconds: Some(1.0),
    };
    let e = launch::record::record_on(&bus, &bad, &AtomicBool::new(false)).unwrap_err().to_string();
    assert!(e.contains("--from") && e.contains("PREFIX/image/NODE"), "{e}");
}
