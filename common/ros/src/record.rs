//! MCAP recordings in ROS 2's profile: frames as `sensor_msgs/msg/Image`, one
//! `expo_msgs/msg/FrameTelemetry` per frame, `sensor_msgs/msg/CameraInfo` when intrinsics are
//! known; every channel `cdr` with its `ros2msg` schema (so `ros2 bag play` takes the file and
//! Foxglove decodes every channel), the summary written at the end (`finish`).

use crate::msg::{self, FrameTelemetry, PinholeInfo};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// rosbag2's QoS description of a reliable, volatile, keep-last 10 publisher (integer enums,
/// which every ROS 2 release reads; durations "infinite").
const QOS_YAML: &str = "- history: 1
  depth: 10
  reliability: 1
  durability: 2
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: 1
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false
";

/// The topics of one camera in a recording: `<base>/image_raw`, `<base>/camera_info`,
/// `<base>/expo_telemetry`.
pub fn topics(base: &str) -> (String, String, String) {
    let b = base.trim_end_matches('/');
    (format!("{b}/image_raw"), format!("{b}/camera_info"), format!("{b}/expo_telemetry"))
}

pub struct Recorder {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    image: u16,
    telemetry: u16,
    info: Option<(u16, PinholeInfo)>,
    frame_id: String,
    seq: u32,
    pub frames: u64,
}

fn err<'a>(path: &'a Path, what: &'a str) -> impl FnOnce(mcap::McapError) -> String + 'a {
    move |e| format!("{}: {what}: {e}", path.display())
}

impl Recorder {
    /// Creates `path` for the camera whose topics start with `base` (e.g. `/camera`), frames
    /// stamped in `frame_id`.
    pub fn create(path: &Path, base: &str, frame_id: &str, info: Option<PinholeInfo>) -> Result<Self, String> {
        crate::rmw::check_topic(base)?;
        if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
        }
        let f = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("expo/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, f))
            .map_err(err(path, "starting the recording"))?;
        let (ti, tc, tt) = topics(base);
        let qos: BTreeMap<String, String> = [("offered_qos_profiles".to_string(), QOS_YAML.to_string())].into();
        let mut channel = |ty: &str, schema: &str, topic: &str| -> Result<u16, String> {
            let s = w.add_schema(ty, "ros2msg", schema.as_bytes()).map_err(err(path, "schema"))?;
            w.add_channel(s, topic, "cdr", &qos).map_err(err(path, "channel"))
        };
        let image = channel(msg::IMAGE_TYPE, msg::IMAGE_SCHEMA, &ti)?;
        let telemetry = channel(msg::TELEMETRY_TYPE, msg::TELEMETRY_SCHEMA, &tt)?;
        let info = match info {
            Some(c) => Some((channel(msg::CAMERA_INFO_TYPE, msg::CAMERA_INFO_SCHEMA, &tc)?, c)),
            None => None,
        };
        Ok(Recorder {
            path: path.to_path_buf(),
            w,
            image,
            telemetry,
            info,
            frame_id: frame_id.into(),
            seq: 0,
            frames: 0,
        })
    }

    fn put(&mut self, channel: u16, t: u64, data: &[u8]) -> Result<(), String> {
        self.seq = self.seq.wrapping_add(1);
        let h = mcap::records::MessageHeader { channel_id: channel, sequence: self.seq, log_time: t, publish_time: t };
        self.w.write_to_known_channel(&h, data).map_err(err(&self.path, "writing"))
    }

    /// One frame (stamped with when the host had it) and what the controller did with it.
    pub fn write(&mut self, f: &wire::ImageFrame, t: Option<&FrameTelemetry>) -> Result<(), String> {
        let stamp = f.host_stamp_ns;
        self.put(self.image, stamp, &msg::image_cdr(f, &self.frame_id, stamp))?;
        if let Some((ch, c)) = self.info {
            self.put(ch, stamp, &msg::camera_info_cdr(&c.scaled(f.width, f.height), &self.frame_id, stamp))?;
        }
        let tm = match t {
            Some(t) => t.clone(),
            None => FrameTelemetry {
                stamp: msg::Time::from_ns(stamp),
                frame_id: self.frame_id.clone(),
                frame: f.frame,
                exposure_us: f.exposure_us,
                gain_db: f.gain_db,
                from_chunk_data: f.meta == wire::FrameMeta::Chunk,
                mean_intensity: mean(f),
                under_fraction: 0.0,
                over_fraction: 0.0,
                latency_ms: 0.0,
                policy_version: f.policy_version,
                collecting: f.collecting,
            },
        };
        self.put(self.telemetry, stamp, &tm.to_cdr())?;
        self.frames += 1;
        Ok(())
    }

    /// Writes the summary (statistics, indexes): a recording not finished has none.
    pub fn finish(mut self) -> Result<u64, String> {
        self.w.finish().map_err(err(&self.path, "finishing"))?;
        Ok(self.frames)
    }
}

/// A frame's mean brightness in [0, 1].
pub fn mean(f: &wire::ImageFrame) -> f64 {
    let n = (f.width as usize * f.height as usize).max(1) as f64;
    wire::mono_values(&f.pixels, f.bits).iter().map(|&v| v as f64).sum::<f64>() / n / 65_535.0
}

/// One frame read back from a recording: the image and, when the recording has it, its
/// telemetry (matched by stamp).
#[derive(Clone, Debug)]
pub struct Recorded {
    pub topic: String,
    pub image: msg::Image,
    pub telemetry: Option<FrameTelemetry>,
}

/// The messages of an MCAP file in memory, in file order, linked to their channels.
///
/// `mcap::MessageStream` (0.26) bounds no record length, so a record claiming nearly 2^64 bytes
/// wraps its `9 + len` and panics on a slice (found by `expo fuzz --target ros`); the sans-io
/// reader under it takes a limit, and no record can be longer than the file.
struct Messages<'a> {
    rest: &'a [u8],
    reader: mcap::sans_io::MessageReader,
}

impl<'a> Messages<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        let options = mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(bytes.len());
        Self { rest: bytes, reader: mcap::sans_io::MessageReader::new_with_options(options) }
    }
}

impl Iterator for Messages<'_> {
    type Item = Result<mcap::Message<'static>, mcap::McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(want)) => {
                    let n = want.min(self.rest.len());
                    self.reader.insert(n).copy_from_slice(&self.rest[..n]);
                    self.reader.notify_read(n);
                    self.rest = &self.rest[n..];
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => return Some(Ok(m)),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Every `sensor_msgs/msg/Image` in an MCAP file, in log-time order, with the
/// `expo_msgs/msg/FrameTelemetry` of the same stamp where there is one. Errors name the file
/// and the message.
pub fn read(path: &Path) -> Result<Vec<Recorded>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    read_bytes(&bytes, path)
}

/// `read` on a recording in memory (`path` names it in errors).
pub fn read_bytes(bytes: &[u8], path: &Path) -> Result<Vec<Recorded>, String> {
    let mut images = Vec::new();
    let mut telemetry = BTreeMap::new();
    for (i, m) in Messages::new(bytes).enumerate() {
        let m = m.map_err(|e| format!("{}: message {i}: {e}", path.display()))?;
        let ty = m.channel.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
        let at = |e: crate::cdr::CdrError| format!("{}: message {i} on {}: {e}", path.display(), m.channel.topic);
        match ty {
            msg::IMAGE_TYPE => {
                images.push((m.log_time, m.channel.topic.clone(), msg::image_from_cdr(&m.data).map_err(at)?))
            }
            msg::TELEMETRY_TYPE => {
                let t = FrameTelemetry::from_cdr(&m.data).map_err(at)?;
                telemetry.insert((m.channel.topic.clone(), t.stamp), t);
            }
            _ => {}
        }
    }
    images.sort_by_key(|x| x.0);
    Ok(images
        .into_iter()
        .map(|(_, topic, image)| {
            let base = topic.strip_suffix("/image_raw").unwrap_or(&topic);
            let telemetry = telemetry.get(&(topics(base).2, image.stamp)).cloned();
            Recorded { topic, image, telemetry }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_reads_back_frame_by_frame_with_its_telemetry() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("rec.mcap");
        let info = PinholeInfo { fx: 400.0, fy: 400.0, cx: 256.0, cy: 192.0, width: 512, height: 384 };
        let mut r = Recorder::create(&p, "/camera", "camera", Some(info)).unwrap();
        for k in 0..3u64 {
            let f = wire::ImageFrame {
                node: "cam".into(),
                frame: 10 + k,
                camera_stamp_ns: 0,
                host_stamp_ns: 1_000_000_000 * (k + 1),
                width: 4,
                height: 2,
                bits: 16,
                exposure_us: 100.0 * (k + 1) as f64,
                gain_db: 0.0,
                meta: wire::FrameMeta::Commanded,
                policy_version: Some(2),
                collecting: false,
                pixels: vec![k as u8; 16],
            };
            r.write(&f, None).unwrap();
        }
        assert_eq!(r.finish().unwrap(), 3);
        let back = read(&p).unwrap();
        assert_eq!(back.len(), 3);
        assert_eq!(back[1].topic, "/camera/image_raw");
        assert_eq!((back[1].image.width, back[1].image.encoding.as_str()), (4, "mono16"));
        let t = back[2].telemetry.as_ref().expect("telemetry of the frame");
        assert_eq!((t.frame, t.exposure_us, t.policy_version), (12, 300.0, Some(2)));
        assert!(read(&d.path().join("none.mcap")).unwrap_err().contains("none.mcap"));
        std::fs::write(d.path().join("junk.mcap"), b"not mcap at all").unwrap();
        assert!(read(&d.path().join("junk.mcap")).unwrap_err().contains("junk.mcap"));
        assert!(Recorder::create(&p, "camera", "c", None).is_err(), "a topic base must be absolute");
    }

    #[test]
    fn a_record_claiming_nearly_two_to_the_64_bytes_is_an_error_not_a_panic() {
        // A real recording's magic and header record, then a schema record whose length field
        // wraps `9 + len` (the input `expo fuzz --target ros` found); also inside a chunk.
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("rec.mcap");
        Recorder::create(&p, "/camera", "camera", None).unwrap().finish().unwrap();
        let good = std::fs::read(&p).unwrap();
        let header_len = u64::from_le_bytes(good[9..17].try_into().unwrap()) as usize;
        let start = &good[..8 + 9 + header_len];
        for len in [u64::MAX - 1, u64::MAX, u64::MAX - 8] {
            let mut top = start.to_vec();
            top.push(0x03);
            top.extend_from_slice(&len.to_le_bytes());
            top.extend_from_slice(&[0; 16]);
            let e = read_bytes(&top, Path::new("huge.mcap")).unwrap_err();
            assert!(e.contains("huge.mcap"), "{e}");
            // A chunk (opcode 6) holding the same record, uncompressed.
            let inner: Vec<u8> = [&[0x03u8][..], &len.to_le_bytes(), &[0; 16]].concat();
            let mut chunk = Vec::new();
            chunk.extend_from_slice(&[0; 16]); // start and end time
            chunk.extend_from_slice(&(inner.len() as u64).to_le_bytes()); // uncompressed size
            chunk.extend_from_slice(&0u32.to_le_bytes()); // no CRC
            chunk.extend_from_slice(&0u32.to_le_bytes()); // compression "" (none)
            chunk.extend_from_slice(&(inner.len() as u64).to_le_bytes());
            chunk.extend_from_slice(&inner);
            let mut chunked = start.to_vec();
            chunked.push(0x06);
            chunked.extend_from_slice(&(chunk.len() as u64).to_le_bytes());
            chunked.extend_from_slice(&chunk);
            let e = read_bytes(&chunked, Path::new("huge.mcap")).unwrap_err();
            assert!(e.contains("huge.mcap"), "{e}");
        }
    }
}
