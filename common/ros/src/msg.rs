//! The messages, as CDR and as `ros2msg` schema text (for MCAP): `sensor_msgs/msg/Image`,
//! `sensor_msgs/msg/CameraInfo`, and expo's per-frame telemetry `expo_msgs/msg/FrameTelemetry`
//! (a type of ours: Foxglove plots it from the schema in the recording; ROS nodes without the
//! package skip it).

use crate::cdr::{CdrError, Reader, Writer};

/// `builtin_interfaces/msg/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the Unix epoch (saturating at 2038's `i32` end).
    pub fn from_ns(ns: u64) -> Time {
        let sec = (ns / 1_000_000_000).min(i32::MAX as u64) as i32;
        Time { sec, nanosec: (ns % 1_000_000_000) as u32 }
    }

    pub fn to_ns(self) -> u64 {
        self.sec.max(0) as u64 * 1_000_000_000 + self.nanosec as u64
    }
}

/// The schema text of `sensor_msgs/msg/Image` and what it uses, in the `ros2msg` layout
/// rosbag2 writes (each dependency after a line of 80 `=` and `MSG: pkg/Name`).
pub const IMAGE_SCHEMA: &str = "\
std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

pub const CAMERA_INFO_SCHEMA: &str = "\
std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
RegionOfInterest roi

================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

/// expo's per-frame record: what the controller did with the frame of the same stamp.
pub const TELEMETRY_SCHEMA: &str = "\
# One controlled frame of an expo camera node (header.stamp: the frame's stamp).
std_msgs/Header header
uint64 frame
float64 exposure_us
float64 gain_db
# true: exposure and gain from the camera's chunk data; false: the command that applied
bool from_chunk_data
float64 mean_intensity
float64 under_fraction
float64 over_fraction
float64 latency_ms
# false: no policy steered the camera (a classical controller, Built-in before weights came, a
# bracket capture); policy_version is then 0 and means nothing
bool has_policy
uint64 policy_version
# true: taken during a burst of brackets for the learner (data collection), the controller
# paused; its exposure is the bracket's, so visual odometry should skip it (the image topic
# withholds these frames; this message still reports them)
bool collecting

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

pub const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";
pub const CAMERA_INFO_TYPE: &str = "sensor_msgs/msg/CameraInfo";
pub const TELEMETRY_TYPE: &str = "expo_msgs/msg/FrameTelemetry";

/// `sensor_msgs/msg/Image`, mono8 or mono16 (little-endian).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub stamp: Time,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: Vec<u8>,
}

/// The ROS encoding name of a depth.
pub fn mono_encoding(bits: u8) -> &'static str {
    if bits == 8 {
        "mono8"
    } else {
        "mono16"
    }
}

/// A camera node's frame as `sensor_msgs/msg/Image` CDR, stamped `stamp_ns`.
pub fn image_cdr(f: &wire::ImageFrame, frame_id: &str, stamp_ns: u64) -> Vec<u8> {
    let t = Time::from_ns(stamp_ns);
    let mut w = Writer::with_capacity(f.pixels.len() + 64 + frame_id.len());
    w.i32(t.sec).u32(t.nanosec).string(frame_id);
    w.u32(f.height).u32(f.width).string(mono_encoding(f.bits)).bool(false);
    w.u32(f.width * (f.bits as u32 / 8)).bytes(&f.pixels);
    w.finish()
}

/// Reads `sensor_msgs/msg/Image` CDR, checking the data holds `step * height` bytes.
pub fn image_from_cdr(b: &[u8]) -> Result<Image, CdrError> {
    let mut r = Reader::new(b)?;
    let stamp = Time { sec: r.i32("header.stamp.sec")?, nanosec: r.u32("header.stamp.nanosec")? };
    let frame_id = r.string("header.frame_id")?;
    let (height, width) = (r.u32("height")?, r.u32("width")?);
    let encoding = r.string("encoding")?;
    let is_bigendian = r.u8("is_bigendian")? != 0;
    let step = r.u32("step")?;
    let data = r.bytes("data")?.to_vec();
    if data.len() as u64 != step as u64 * height as u64 {
        return Err(CdrError { field: "data", msg: format!("{} bytes, step {step} x height {height}", data.len()) });
    }
    Ok(Image { stamp, frame_id, height, width, encoding, is_bigendian, step, data })
}

/// `sensor_msgs/msg/CameraInfo` of a pinhole camera without distortion (`plumb_bob`, zero
/// coefficients): K from the intrinsics, R identity, P = [K | 0].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeInfo {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeInfo {
    /// The same camera for frames of `width` x `height` (a calibration at another size).
    pub fn scaled(&self, width: u32, height: u32) -> PinholeInfo {
        if (width, height) == (self.width, self.height) || self.width == 0 || self.height == 0 {
            return *self;
        }
        let (sx, sy) = (width as f64 / self.width as f64, height as f64 / self.height as f64);
        PinholeInfo { fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy, width, height }
    }
}

pub fn camera_info_cdr(c: &PinholeInfo, frame_id: &str, stamp_ns: u64) -> Vec<u8> {
    let t = Time::from_ns(stamp_ns);
    let mut w = Writer::default();
    w.i32(t.sec).u32(t.nanosec).string(frame_id);
    w.u32(c.height).u32(c.width).string("plumb_bob").f64_seq(&[0.0; 5]);
    w.f64_array(&[c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0]);
    w.f64_array(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    w.f64_array(&[c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]);
    w.u32(1).u32(1);
    w.u32(0).u32(0).u32(0).u32(0).bool(false);
    w.finish()
}

/// `expo_msgs/msg/FrameTelemetry`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameTelemetry {
    pub stamp: Time,
    pub frame_id: String,
    pub frame: u64,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub from_chunk_data: bool,
    pub mean_intensity: f64,
    pub under_fraction: f64,
    pub over_fraction: f64,
    pub latency_ms: f64,
    /// The policy that chose the next setting; none while none steers (`has_policy` false on
    /// the wire).
    pub policy_version: Option<u64>,
    /// Taken during a burst of data collection (see the message definition).
    pub collecting: bool,
}

impl FrameTelemetry {
    /// A frame's figures as the camera node keeps them (`wire::CameraTelemetry`, the one
    /// struct they are declared in), as this message: stamped, under `frame_id`, and whether
    /// the exposure was the camera's own (chunk data).
    pub fn from_wire(t: &wire::CameraTelemetry, stamp: Time, frame_id: &str, from_chunk_data: bool) -> Self {
        FrameTelemetry {
            stamp,
            frame_id: frame_id.to_string(),
            frame: t.frame,
            exposure_us: t.exposure_us,
            gain_db: t.gain_db,
            from_chunk_data,
            mean_intensity: t.mean_intensity,
            under_fraction: t.under_fraction,
            over_fraction: t.over_fraction,
            latency_ms: t.latency_ms,
            policy_version: t.policy_version,
            collecting: t.collecting,
        }
    }

    pub fn to_cdr(&self) -> Vec<u8> {
        let mut w = Writer::default();
        w.i32(self.stamp.sec).u32(self.stamp.nanosec).string(&self.frame_id);
        w.u64(self.frame).f64(self.exposure_us).f64(self.gain_db).bool(self.from_chunk_data);
        w.f64(self.mean_intensity).f64(self.under_fraction).f64(self.over_fraction).f64(self.latency_ms);
        w.bool(self.policy_version.is_some()).u64(self.policy_version.unwrap_or(0));
        w.bool(self.collecting);
        w.finish()
    }

    pub fn from_cdr(b: &[u8]) -> Result<Self, CdrError> {
        let mut r = Reader::new(b)?;
        Ok(FrameTelemetry {
            stamp: Time { sec: r.i32("header.stamp.sec")?, nanosec: r.u32("header.stamp.nanosec")? },
            frame_id: r.string("header.frame_id")?,
            frame: r.u64("frame")?,
            exposure_us: r.f64("exposure_us")?,
            gain_db: r.f64("gain_db")?,
            from_chunk_data: r.bool("from_chunk_data")?,
            mean_intensity: r.f64("mean_intensity")?,
            under_fraction: r.f64("under_fraction")?,
            over_fraction: r.f64("over_fraction")?,
            latency_ms: r.f64("latency_ms")?,
            policy_version: {
                let has = r.bool("has_policy")?;
                let v = r.u64("policy_version")?;
                has.then_some(v)
            },
            collecting: r.bool("collecting")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bits: u8) -> wire::ImageFrame {
        let n = 3 * 2 * (bits as usize / 8);
        wire::ImageFrame {
            node: "cam".into(),
            frame: 9,
            camera_stamp_ns: 0,
            host_stamp_ns: 0,
            width: 3,
            height: 2,
            bits,
            exposure_us: 100.0,
            gain_db: 0.0,
            meta: wire::FrameMeta::Commanded,
            policy_version: None,
            collecting: false,
            pixels: (0..n as u8).collect(),
        }
    }

    #[test]
    fn images_have_rosbags_layout_and_read_back() {
        // The layout worked out by hand from the CDR rules: frame_id "cam" (length 4 with the
        // NUL), then height, width, "mono8" (6 with the NUL, ending at body offset 34),
        // is_bigendian, 1 byte of padding to put step at 36, step, data.
        let b = image_cdr(&frame(8), "cam", 1_500_000_000_250);
        let want: Vec<u8> = [
            &[0u8, 1, 0, 0][..],
            &1500u32.to_le_bytes(),
            &250u32.to_le_bytes(),
            &[4, 0, 0, 0, b'c', b'a', b'm', 0],
            &2u32.to_le_bytes(),
            &3u32.to_le_bytes(),
            &[6, 0, 0, 0, b'm', b'o', b'n', b'o', b'8', 0],
            &[0, 0],
            &3u32.to_le_bytes(),
            &[6, 0, 0, 0, 0, 1, 2, 3, 4, 5],
        ]
        .concat();
        assert_eq!(b, want);
        let m = image_from_cdr(&image_cdr(&frame(16), "cam", 7)).unwrap();
        assert_eq!((m.encoding.as_str(), m.step, m.data.len(), m.stamp.nanosec), ("mono16", 6, 12, 7));
        let mut bad = b.clone();
        bad.truncate(b.len() - 1);
        assert_eq!(image_from_cdr(&bad).unwrap_err().field, "data");
    }

    #[test]
    fn camera_info_is_357_bytes_with_five_coefficients() {
        // The size mcap-ros2-support's serialiser gives for frame_id "camera" and plumb_bob with
        // five coefficients (alignment of d, k, r, p to 8 included).
        let c = PinholeInfo { fx: 500.0, fy: 501.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
        assert_eq!(camera_info_cdr(&c, "camera", 0).len(), 357);
    }

    #[test]
    fn telemetry_round_trips() {
        let t = FrameTelemetry {
            stamp: Time::from_ns(3_000_000_001),
            frame_id: "cam".into(),
            frame: 70_000,
            exposure_us: 812.5,
            gain_db: 1.0,
            from_chunk_data: true,
            mean_intensity: 0.5,
            under_fraction: 0.01,
            over_fraction: 0.02,
            latency_ms: 0.3,
            policy_version: Some(4),
            collecting: true,
        };
        assert_eq!(FrameTelemetry::from_cdr(&t.to_cdr()).unwrap(), t);
        // No policy and a policy of version 0 are two things.
        for v in [None, Some(0)] {
            let t = FrameTelemetry { policy_version: v, ..t.clone() };
            assert_eq!(FrameTelemetry::from_cdr(&t.to_cdr()).unwrap().policy_version, v);
        }
        assert_eq!(Time::from_ns(3_000_000_001), Time { sec: 3, nanosec: 1 });
    }
}
