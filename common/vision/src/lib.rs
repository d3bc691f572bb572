//! expo's vision: ORB features and matching (`features`), two-view geometry (`geometry`),
//! bundle adjustment (`ba`), a bag-of-words vocabulary in ORB-SLAM3's format (`vocabulary`) and
//! keyframe visual odometry (`vo`), on OpenCV's features2d and calib3d. The feat and pose
//! rewards and the evaluation build on it (`sim`); the camera node does not.

pub mod ba;
pub mod features;
pub mod geometry;
pub mod vo;
pub mod vocabulary;
