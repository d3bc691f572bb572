//! expo's one integration-test binary: a module per area, one shared fixture module.

/// Temp dirs, the shared real data, small sequences written on the fly.
mod fixture;

/// The SAC agent: replay buffer, weights, checkpoints, policy tools.
mod agent;
/// Malformed input of every kind gives an error naming the file and line or field.
mod bad_input;
/// The camera node: Aravis's fake GigE Vision camera and the simulated camera, hot swaps.
mod camera;
/// The `expo` commands end to end.
mod cli;
/// The robot's bursts of brackets uploaded, signed, to the dataset store over Zenoh.
mod collect;
/// The classical baselines behind the controller trait.
mod controllers;
/// Response validation and calibration on real BorealHDR brackets.
mod crf;
/// The sequence loader, the synthetic generator and the BorealHDR importer.
mod dataset;
/// Learner and actor processes over Zenoh on loopback, the launcher, the monitor; the in-memory bus.
mod distributed;
/// The environment: stacking, augmentation, episodes, the three rewards.
mod env;
/// The evaluation harness, its outputs, and our relative pose error against evo's.
mod eval;
/// Our cross-checked matcher against OpenCV's BFMatcher on real descriptors.
mod features;
/// Structure-aware fuzzing of every parser of outside input, on a short budget.
mod fuzz;
/// The loop back from the robot against a hostile peer (a Python Zenoh session) and a full disk.
mod hostile;
/// The table's judges: ORB-SLAM3 with our vocabulary, saved frames, exposure sensitivity.
mod judge;
/// The crate layers Cargo enforces, read from `cargo tree`.
mod layers;
/// Learning, not just running: a small policy trained on CPU beats random and untrained ones.
mod learning;
/// Separate hosts (network namespaces) joined through a Zenoh router.
mod netbed;
/// Exposure synthesis against the formula, seed choice, response files.
mod photometric;
/// The camera node's frames to ROS 2 (rmw_zenoh) and MCAP, checked by decoders nobody here wrote.
mod ros;
