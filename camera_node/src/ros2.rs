//! The camera as a ROS 2 publisher over rmw_zenoh's wire format (see `ros::rmw`): frames as
//! `sensor_msgs/msg/Image` on `--ros-topic`, and `sensor_msgs/msg/CameraInfo` on the sibling
//! `camera_info` topic when intrinsics are given, with the liveliness tokens that put the node
//! and its publishers in the ROS graph. A ROS 2 system reaches it through its Zenoh router
//! (`rmw_zenohd`): connect the camera node to it (`--connect tcp/ROUTER:7447`).

use bus::{AttachedPublisher, Bus, Declared};
use ros::msg::{self, PinholeInfo};
use ros::rmw;

struct Topic {
    publisher: AttachedPublisher,
    gid: [u8; 16],
    sequence: i64,
}

impl Topic {
    fn put(&mut self, cdr: Vec<u8>, stamp_ns: u64) -> bus::Result<()> {
        self.sequence += 1;
        let a = rmw::attachment(self.sequence, stamp_ns as i64, &self.gid);
        self.publisher.put(cdr, &a)
    }
}

pub struct Ros2Out {
    image: Topic,
    info: Option<(Topic, PinholeInfo)>,
    frame_id: String,
    _tokens: Vec<Declared>,
}

/// `/a/b/image_raw` -> `/a/b` (`""` for a topic at the root).
pub fn namespace(topic: &str) -> &str {
    topic.rsplit_once('/').map_or("", |(ns, _)| ns)
}

/// `/a/b/image_raw` -> `/a/b/camera_info`.
pub fn info_topic(image_topic: &str) -> String {
    format!("{}/camera_info", namespace(image_topic))
}

impl Ros2Out {
    /// Declares the publishers and tokens of node `node` (an expo node name) in ROS domain
    /// `domain`.
    pub fn open(
        bus: &Bus,
        domain: u32,
        topic: &str,
        node: &str,
        frame_id: &str,
        info: Option<PinholeInfo>,
    ) -> anyhow::Result<Self> {
        rmw::check_topic(topic).map_err(|e| anyhow::anyhow!("--ros-topic: {e}"))?;
        anyhow::ensure!(domain <= rmw::MAX_DOMAIN, "--ros-domain {domain}: 0 to {}", rmw::MAX_DOMAIN);
        let zid = bus.zid().ok_or_else(|| anyhow::anyhow!("--ros2 needs a Zenoh bus"))?;
        let node = rmw::node_name(node);
        let mut tokens = vec![bus.token(&rmw::node_token(domain, &zid, 0, &node))?];
        let mut topic_of = |entity: u32, name: &str, ty: &str, hash: &str| -> anyhow::Result<Topic> {
            let token = rmw::publisher_token(domain, &zid, 0, entity, &node, name, ty, hash, rmw::QOS_RELIABLE_10);
            let publisher = bus.attached_publisher(&rmw::data_key(domain, name, ty, hash))?;
            tokens.push(bus.token(&token)?);
            Ok(Topic { publisher, gid: rmw::gid(&token), sequence: 0 })
        };
        let image = topic_of(1, topic, msg::IMAGE_TYPE, rmw::IMAGE_HASH)?;
        let info = match info {
            Some(c) => Some((topic_of(2, &info_topic(topic), msg::CAMERA_INFO_TYPE, rmw::CAMERA_INFO_HASH)?, c)),
            None => None,
        };
        tracing::info!(
            "ROS 2 (rmw_zenoh, domain {domain}): node /{node} publishes {topic}{}",
            if info.is_some() { format!(" and {}", info_topic(topic)) } else { String::new() }
        );
        Ok(Ros2Out { image, info, frame_id: frame_id.to_string(), _tokens: tokens })
    }

    /// One frame, stamped with when the host had it (and its camera info, same stamp).
    pub fn publish(&mut self, f: &wire::ImageFrame) -> anyhow::Result<()> {
        let stamp = f.host_stamp_ns;
        self.image.put(msg::image_cdr(f, &self.frame_id, stamp), stamp)?;
        if let Some((t, c)) = &mut self.info {
            t.put(msg::camera_info_cdr(&c.scaled(f.width, f.height), &self.frame_id, stamp), stamp)?;
        }
        Ok(())
    }
}
