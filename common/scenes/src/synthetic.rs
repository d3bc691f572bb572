//! The embedded synthetic dataset: procedural HDR scenes seen by a moving camera, rendered
//! through a response curve into exposure brackets with sensor noise. Deterministic from a seed
//! (each bracket draws from its own RNG stream, so brackets render in parallel), with the camera
//! trajectory as ground truth.
//!
//! A scene is a set of textured rectangles (walls, floors, windows, pillars) lit by point lamps,
//! an optional sun with hard shadows, an ambient term, and a sky for rays that escape. The
//! renderer ray-casts each pixel with 2x2 supersampling to get scene radiance `L`; an image taken
//! with exposure `e` records `X = L * e * RADIANCE_SCALE` through the response, with shot and read
//! noise, quantised to 12 bits and stored in 16 (like BorealHDR's data).

use imaging::exposure::Exposure;
use imaging::image::Image;
use imaging::response::Response;
use imaging::trajectory::StampedPose;
use imaging::{Error, Result};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;

type V3 = Vector3<f32>;

/// The paper's bracket: 50 µs, 200 µs, 1 ms, 5 ms, 20 ms at 0 dB.
pub const PAPER_BRACKET_US: [f64; 5] = [50.0, 200.0, 1000.0, 5000.0, 20000.0];
/// Linear sensor value per unit radiance per µs: a wall of radiance 0.2 reads 0.2 at 5 ms.
const RADIANCE_SCALE: f32 = 2.0e-4;
/// Full-well in linear units (shot noise variance = X / FULL_WELL) and read noise sigma.
const FULL_WELL: f32 = 8000.0;
const READ_NOISE: f32 = 6.0e-4;
/// Seconds between two images of a bracket, and between brackets.
const IMAGE_PERIOD_S: f64 = 0.05;

/// The scenes the generator knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneKind {
    /// A dim lamp-lit corridor, then through a door into a sunlit alley (6.5 EV brighter).
    Corridor,
    /// Driving out of a dim tunnel into sunlight.
    Tunnel,
    /// An office whose lights are switched off, then on again.
    Switch,
    /// An outdoor courtyard with sunlit walls, hard shadows and sky.
    Courtyard,
    /// An underground car park: dim lamps between rows of pillars, a turn toward a daylight
    /// opening in the side wall and back, then out through the exit into a sunlit yard.
    Parking,
    /// A corridor with ceiling lamps, walking toward a bright window at its end: the gentle
    /// scene (the corridor before its alley), for smoke tests and a first look.
    Hallway,
}

impl SceneKind {
    pub const ALL: [SceneKind; 6] = [
        SceneKind::Corridor,
        SceneKind::Tunnel,
        SceneKind::Switch,
        SceneKind::Courtyard,
        SceneKind::Parking,
        SceneKind::Hallway,
    ];
    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Corridor => "corridor",
            SceneKind::Tunnel => "tunnel",
            SceneKind::Switch => "switch",
            SceneKind::Courtyard => "courtyard",
            SceneKind::Parking => "parking",
            SceneKind::Hallway => "hallway",
        }
    }
    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name).ok_or_else(|| {
            let names: Vec<_> = Self::ALL.iter().map(|k| k.name()).collect();
            Error::invalid("scene", format!("unknown scene `{name}`; known: {}", names.join(", ")))
        })
    }
    /// Fractions of the sequence during which the lamps are off (only the switch scene).
    pub fn lights_off(self) -> Option<(f64, f64)> {
        (self == SceneKind::Switch).then_some((0.35, 0.6))
    }
}

/// Bumped whenever a scene's geometry, light or camera path changes, so that a sequence made
/// before can be told stale (`generator.txt`; 2: the corridor's alley, the hallway).
pub const GENERATOR_VERSION: u32 = 2;

/// Generator settings.
#[derive(Clone, Debug)]
pub struct GeneratorConfig {
    pub scene: SceneKind,
    pub brackets: usize,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    /// Exposure times of one bracket, µs (gain 0).
    pub bracket_us: Vec<f64>,
    /// Response the images are rendered through (written to `crf.yaml`).
    pub response: Response,
    /// Brackets the whole camera path would take (default `brackets`): with more, the sequence
    /// is the path's first `brackets` at that pace (a short sequence that moves as a long one).
    pub path_brackets: Option<usize>,
}

impl GeneratorConfig {
    pub fn new(scene: SceneKind, brackets: usize, seed: u64) -> Self {
        GeneratorConfig {
            scene,
            brackets,
            seed,
            width: 256,
            height: 192,
            bracket_us: PAPER_BRACKET_US.to_vec(),
            response: default_response(),
            path_brackets: None,
        }
    }
    /// Focal length in pixels (about 64 degrees horizontal field of view).
    pub fn focal(&self) -> f64 {
        0.8 * self.width as f64
    }
    /// What `generator.txt` says of a sequence generated from this configuration (the response
    /// it was rendered through is its `crf.yaml`).
    pub fn describe(&self) -> String {
        format!(
            "expo synthetic generator {GENERATOR_VERSION}: scene {}, seed {}, {}x{}, {} brackets of {:?} us, path {} brackets\n",
            self.scene.name(),
            self.seed,
            self.width,
            self.height,
            self.brackets,
            self.bracket_us,
            self.path_brackets.unwrap_or(self.brackets)
        )
    }
    /// Whether `out` already holds exactly this generation: its `generator.txt` and `crf.yaml`
    /// say so (a sequence from an older scene version, or with other settings, does not).
    pub fn generated_in(&self, out: &Path) -> bool {
        let read = |name: &str| std::fs::read_to_string(out.join(name)).ok();
        out.join("cam0.txt").is_file()
            && read("generator.txt").as_deref() == Some(self.describe().as_str())
            && read("crf.yaml").as_deref() == Some(self.response.to_g_func_yaml().as_str())
    }
}

/// The generator's own camera response: `X = I^2.2 + 0.002` (a gamma curve with a black
/// floor), so `G(I) = ln(I^2.2 + 0.002)`. Strictly increasing, finite at 0.
pub fn default_response() -> Response {
    let g = (0..256).map(|z| ((z as f64 / 255.0).powf(2.2) + BLACK).ln()).collect();
    Response::from_samples(g, Path::new("<synthetic response>")).expect("the built-in response is strictly increasing")
}
const BLACK: f64 = 0.002;

// ---------------------------------------------------------------------------------------------
// Procedural textures

fn hash(a: i64, b: i64, seed: u64) -> f32 {
    let mut x = (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ seed;
    x ^= x >> 30;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^= x >> 31;
    (x >> 40) as f32 / (1u64 << 24) as f32
}

fn value_noise(x: f32, y: f32, seed: u64) -> f32 {
    let (ix, iy) = (x.floor(), y.floor());
    let (fx, fy) = (x - ix, y - iy);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (ix as i64, iy as i64);
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + sx * (b - a);
    let bot = c + sx * (d - c);
    top + sy * (bot - top)
}

fn fbm(x: f32, y: f32, seed: u64) -> f32 {
    0.5 * value_noise(x, y, seed)
        + 0.3 * value_noise(2.1 * x, 2.1 * y, seed ^ 1)
        + 0.2 * value_noise(4.3 * x, 4.3 * y, seed ^ 2)
}

/// Tiles with grout, random tile brightness, "posters" with a contrasting inner square, and
/// low-frequency stains: plenty of corners for ORB at every distance.
#[derive(Clone, Copy, Debug)]
struct Texture {
    seed: u64,
    /// Tile size in metres.
    tile: f32,
    albedo: f32,
    /// Probability that a tile carries a poster.
    posters: f32,
}

impl Texture {
    fn albedo(&self, u: f32, v: f32) -> f32 {
        let (tu, tv) = (u / self.tile, v / self.tile);
        let (iu, iv) = (tu.floor() as i64, tv.floor() as i64);
        let (fu, fv) = (tu - tu.floor(), tv - tv.floor());
        let mut a = 0.55 + 0.45 * hash(iu, iv, self.seed);
        if fu < 0.05 || fv < 0.05 {
            a = 0.25;
        } else if hash(iu, iv, self.seed ^ 7) < self.posters && (0.2..0.8).contains(&fu) && (0.25..0.75).contains(&fv) {
            let p = 0.08 + 0.9 * hash(iu, iv, self.seed ^ 11);
            let inner = (0.35..0.55).contains(&fu) && (0.4..0.6).contains(&fv);
            a = if inner { 1.05 - p } else { p };
        }
        a * self.albedo * (0.7 + 0.3 * fbm(u * 1.7, v * 1.7, self.seed ^ 3))
    }
}

// ---------------------------------------------------------------------------------------------
// Scene description

#[derive(Clone, Copy, Debug)]
struct Rect {
    origin: V3,
    u: V3,
    v: V3,
    normal: V3,
    tex: Texture,
    /// Emitted radiance scale (windows); 0 for ordinary surfaces.
    emission: f32,
    /// Receives sunlight (outdoor surfaces).
    sunlit: bool,
    u_len2: f32,
    v_len2: f32,
}

impl Rect {
    fn new(origin: V3, u: V3, v: V3, tex: Texture) -> Self {
        Rect {
            origin,
            u,
            v,
            normal: u.cross(&v).normalize(),
            tex,
            emission: 0.0,
            sunlit: false,
            u_len2: u.norm_squared(),
            v_len2: v.norm_squared(),
        }
    }
    /// Distance along the ray and texture coordinates (metres) of a hit.
    #[inline]
    fn hit(&self, o: &V3, d: &V3) -> Option<(f32, f32, f32)> {
        let denom = self.normal.dot(d);
        if denom.abs() < 1e-7 {
            return None;
        }
        let t = self.normal.dot(&(self.origin - o)) / denom;
        if t <= 1e-4 {
            return None;
        }
        let p = o + d * t - self.origin;
        let a = p.dot(&self.u) / self.u_len2;
        let b = p.dot(&self.v) / self.v_len2;
        if (0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b) {
            Some((t, a * self.u_len2.sqrt(), b * self.v_len2.sqrt()))
        } else {
            None
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Lamp {
    pos: V3,
    intensity: f32,
    /// Lamps the switch scene turns off.
    switchable: bool,
}

#[derive(Clone, Debug)]
struct Scene {
    rects: Vec<Rect>,
    lamps: Vec<Lamp>,
    /// Direction toward the sun (unit) and its irradiance.
    sun: Option<(V3, f32)>,
    ambient: f32,
    sky: f32,
    /// Skylight on sunlit surfaces, in shadow or not (0 but for parking's yard).
    sky_fill: f32,
}

struct Builder {
    scene: Scene,
    seed: u64,
    n: u64,
}

impl Builder {
    fn new(seed: u64, ambient: f32, sky: f32) -> Self {
        Builder {
            scene: Scene { rects: Vec::new(), lamps: Vec::new(), sun: None, ambient, sky, sky_fill: 0.0 },
            seed,
            n: 0,
        }
    }
    fn tex(&mut self, tile: f32, albedo: f32, posters: f32) -> Texture {
        self.n += 1;
        Texture { seed: self.seed.wrapping_mul(1000).wrapping_add(self.n), tile, albedo, posters }
    }
    fn rect(&mut self, origin: [f32; 3], u: [f32; 3], v: [f32; 3], tile: f32, albedo: f32, posters: f32) -> &mut Rect {
        let tex = self.tex(tile, albedo, posters);
        self.scene.rects.push(Rect::new(origin.into(), u.into(), v.into(), tex));
        self.scene.rects.last_mut().expect("just pushed")
    }
    /// An axis-aligned box seen from inside (walls, floor, ceiling), optionally without its far
    /// (+z) end and with a window cut into that end.
    fn room(&mut self, lo: [f32; 3], hi: [f32; 3], albedo: f32, open_end: bool) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        let (dx, dy, dz) = (x1 - x0, y1 - y0, z1 - z0);
        self.rect([x0, y0, z0], [0.0, 0.0, dz], [0.0, dy, 0.0], 0.8, albedo, 0.25); // left wall
        self.rect([x1, y0, z0], [0.0, 0.0, dz], [0.0, dy, 0.0], 0.8, albedo, 0.25); // right wall
        self.rect([x0, y1, z0], [dx, 0.0, 0.0], [0.0, 0.0, dz], 0.5, albedo * 0.8, 0.05); // floor
        self.rect([x0, y0, z0], [dx, 0.0, 0.0], [0.0, 0.0, dz], 0.6, albedo * 1.2, 0.0); // ceiling
        self.rect([x0, y0, z0], [dx, 0.0, 0.0], [0.0, dy, 0.0], 0.8, albedo, 0.3); // near end
        if !open_end {
            self.rect([x0, y0, z1], [dx, 0.0, 0.0], [0.0, dy, 0.0], 0.8, albedo, 0.3);
            // far end
        }
    }
    /// The wall closing a room that `room` left open at `z`: from `lo` to `hi` (x, y), with an
    /// opening between `door` (x) from the floor up to `lintel` under the ceiling.
    fn wall_with_opening(&mut self, lo: [f32; 2], hi: [f32; 2], z: f32, door: [f32; 2], lintel: f32, albedo: f32) {
        let ([x0, y0], [x1, y1]) = (lo, hi);
        self.rect([x0, y0, z], [door[0] - x0, 0.0, 0.0], [0.0, y1 - y0, 0.0], 0.8, albedo, 0.3);
        self.rect([door[1], y0, z], [x1 - door[1], 0.0, 0.0], [0.0, y1 - y0, 0.0], 0.8, albedo, 0.3);
        self.rect([door[0], y0, z], [door[1] - door[0], 0.0, 0.0], [0.0, lintel, 0.0], 0.8, albedo, 0.3);
    }
    /// A window: an emitting rectangle just in front of the wall at `z`.
    fn window(&mut self, x: [f32; 2], y: [f32; 2], z: f32, radiance: f32) {
        let r = self.rect([x[0], y[0], z], [x[1] - x[0], 0.0, 0.0], [0.0, y[1] - y[0], 0.0], 0.9, 1.0, 0.4);
        r.emission = radiance;
    }
    /// A closed box seen from outside (pillars, buildings), lit by the sun.
    fn block(&mut self, lo: [f32; 3], hi: [f32; 3], albedo: f32) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        let (dx, dy, dz) = (x1 - x0, y1 - y0, z1 - z0);
        for r in [
            ([x0, y0, z0], [0.0, 0.0, dz], [0.0, dy, 0.0]),
            ([x1, y0, z0], [0.0, 0.0, dz], [0.0, dy, 0.0]),
            ([x0, y0, z0], [dx, 0.0, 0.0], [0.0, dy, 0.0]),
            ([x0, y0, z1], [dx, 0.0, 0.0], [0.0, dy, 0.0]),
            ([x0, y0, z0], [dx, 0.0, 0.0], [0.0, 0.0, dz]),
        ] {
            self.rect(r.0, r.1, r.2, 0.7, albedo, 0.3).sunlit = true;
        }
    }
    fn lamp(&mut self, pos: [f32; 3], intensity: f32, switchable: bool) {
        self.scene.lamps.push(Lamp { pos: pos.into(), intensity, switchable });
    }
}

/// Camera pose (camera-to-world, OpenCV axes: x right, y down, z forward) at progress s in [0,1].
fn camera_pose(kind: SceneKind, s: f64) -> Isometry3<f64> {
    use std::f64::consts::PI;
    let (pos, yaw, pitch) = match kind {
        SceneKind::Corridor | SceneKind::Hallway => {
            let z = 1.0 + 24.0 * s;
            (
                Vector3::new(0.35 * (2.0 * PI * 1.5 * s).sin(), 0.0, z),
                0.25 * (2.0 * PI * 2.0 * s).sin(),
                0.05 * (2.0 * PI * 3.0 * s).sin(),
            )
        }
        SceneKind::Tunnel => {
            // The last 24 m of the tunnel and 12 m outside (the portal at z = 60, s = 2/3): 12 cm
            // a bracket. From z = 4 to 84 (27 cm a bracket, 54 at x2) ORB-SLAM3 kept 0-10 of 150
            // frames of any controller at x2, so motion decided. The light changes by 7.4 EV at
            // the portal (mid-grey at about 200 ms inside, 1.3 ms outside), more than one
            // exposure holds: on held-out seed 2 at 512x384 and x1, held 1.5, 15 and 150 ms kept
            // 184, 1 and 203 of 300 frames tracked by ORB-SLAM3, Built-in 297. At x2 everyone
            // lost the portal (101 of 150 at best).
            let z = 36.0 + 36.0 * s;
            (
                Vector3::new(0.6 * (2.0 * PI * s).sin(), -0.2, z),
                0.12 * (2.0 * PI * 2.5 * s).sin(),
                0.04 * (2.0 * PI * 4.0 * s).sin(),
            )
        }
        SceneKind::Switch => {
            // 2-4 cm a bracket: with 1-2 cm (x from -1.8 to 1.8, z swinging 0.8) ORB-SLAM3's
            // jitter on tracked pairs (1.2-1.6 cm at 512x384) was as large as the motion, and a
            // camera estimated never to move scored 0.017 against the best controller's 0.012.
            let x = -2.2 + 4.4 * s;
            (
                Vector3::new(x, 0.0, -1.5 + 1.8 * (2.0 * PI * s).sin()),
                0.45 * (2.0 * PI * 1.5 * s).sin(),
                0.08 * (2.0 * PI * 2.0 * s).sin(),
            )
        }
        SceneKind::Courtyard => {
            let a = 2.0 * PI * 0.9 * s;
            let pos = Vector3::new(7.0 * a.cos(), 0.0, 7.0 * a.sin());
            // Walk along the circle (tangent heading), glancing in and out. The yaw peaks at 1.6
            // degrees a bracket (3.2 at x2): with a 0.5 rad glance it reached 2.9 (5.8 at x2), and
            // at 0.3 rad 2.15 (4.3), and ORB-SLAM3 lost Built-in and Zhang 2024 at each peak, well
            // exposed or not (no pixel saturated; held-out seed 2 at x2, 256x192).
            let heading = (-(a.sin()), a.cos());
            let yaw = heading.0.atan2(heading.1) + 0.15 * (2.0 * PI * 3.0 * s).sin();
            (pos, yaw, -0.12 + 0.08 * (2.0 * PI * 2.0 * s).sin())
        }
        SceneKind::Parking => {
            // Half in the hall, half outside (the exit at z = 30, s = 1/2): 10 cm a bracket. In the
            // hall a turn of about 46 degrees toward the daylight opening in the right wall and
            // back around s = 0.2 (1.5 degrees a bracket at its peak, 3 at x2: at 4.7 at x2
            // motion alone lost ORB-SLAM3), then out through the exit into a sunlit yard with a
            // glance left around s = 0.78. The hall's mid-grey exposure is 6.5 EV over the
            // yard's (50-100 ms against 1.0 ms on held-out seed 2) and the path spends as long in
            // each, so no held exposure serves both: with the exit only a glare at the end of a
            // 32 m hall (3.1 EV along the path), a fixed 5 ms was in the leading group at x2
            // under ORB-SLAM3, which forgives under-exposure; now no held exposure of 5-40 ms is
            // in a group. At x2 every column, held ones too, is still lost early in the hall
            // (its first 30 frames) in some runs: a slower turn did not stop it.
            let bump = |c: f64, w: f64| (-((s - c) / w).powi(2)).exp();
            let yaw = 0.8 * bump(0.2, 0.09) - 0.4 * bump(0.78, 0.07) + 0.05 * (2.0 * PI * 3.0 * s).sin();
            let z = 15.0 + 30.0 * s;
            // Toward the right wall while looking at its opening (between the pillars at z = 17
            // and 23), so daylight fills most of the view.
            let x = 4.2 * bump(0.2, 0.07) + 0.3 * (2.0 * PI * s).sin();
            (Vector3::new(x, 0.05 * (2.0 * PI * 5.0 * s).sin(), z), yaw, 0.04 * (2.0 * PI * 2.0 * s).sin())
        }
    };
    let rot =
        Rotation3::from_axis_angle(&Vector3::y_axis(), yaw) * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch);
    Isometry3::from_parts(Translation3::from(pos), UnitQuaternion::from_rotation_matrix(&rot))
}

fn build_scene(kind: SceneKind, seed: u64) -> Scene {
    match kind {
        SceneKind::Corridor => {
            // A lamp-lit corridor (its first half, z < 13) ending in a wall with a door onto a
            // sunlit alley open to the sky (its second half): the door is a small glare until
            // the camera is nearly through it, then the view turns bright within a few brackets.
            // Mid-grey at about 62 ms inside, 0.7-0.85 ms in the alley (6.5 EV; held-out seed 2
            // at 512x384). Tuned under ORB-SLAM3 at x2: with the alley half as bright (sun 4,
            // fill 1.5, 5.5 EV) a held 8 ms was in the leading group; with the corridor darker
            // instead (lamps 0.1, 125 ms, so gain noise) every controller was lost and held 6
            // and 13 ms led. Built-in loses the door (its lag); Zhang and Kim expose for the
            // alley through it early, leave the corridor 2-5 EV dark, and keep tracking.
            let mut b = Builder::new(seed, 0.01, 6.0);
            b.room([-1.5, -1.4, -1.0], [1.5, 1.2, 13.0], 0.6, true);
            b.wall_with_opening([-1.5, -1.4], [1.5, 1.2], 13.0, [-0.8, 0.8], 0.4, 0.6);
            for k in 0..4 {
                b.lamp([0.0, -1.3, 0.5 + 4.0 * k as f32], 0.2, false);
            }
            // The alley: walls 6 m high, no roof, a building at its end; no posters outdoors
            // (as on parking's yard: their dark squares let a held over-exposure track).
            let outdoors = b.scene.rects.len();
            b.rect([-2.5, -5.0, 13.0], [0.0, 0.0, 19.0], [0.0, 6.2, 0.0], 0.8, 0.55, 0.0);
            b.rect([2.5, -5.0, 13.0], [0.0, 0.0, 19.0], [0.0, 6.2, 0.0], 0.8, 0.5, 0.0);
            b.rect([-2.5, 1.2, 13.0], [5.0, 0.0, 0.0], [0.0, 0.0, 19.0], 0.5, 0.4, 0.0);
            b.rect([-2.5, -5.0, 32.0], [5.0, 0.0, 0.0], [0.0, 6.2, 0.0], 0.7, 0.55, 0.0);
            b.scene.rects[outdoors..].iter_mut().for_each(|r| r.sunlit = true);
            b.scene.sun = Some((V3::new(0.3, -0.7, -0.65).normalize(), 8.0));
            b.scene.sky_fill = 3.0;
            b.scene
        }
        SceneKind::Hallway => {
            let mut b = Builder::new(seed, 0.01, 0.0);
            b.room([-1.5, -1.4, -1.0], [1.5, 1.2, 30.0], 0.6, false);
            b.window([-1.1, 1.1], [-1.0, 0.7], 29.98, 8.0);
            for k in 0..7 {
                b.lamp([0.0, -1.3, 2.0 + 4.0 * k as f32], 1.0, false);
            }
            b.lamp([0.0, -0.15, 29.3], 40.0, false);
            b.scene
        }
        SceneKind::Tunnel => {
            let mut b = Builder::new(seed, 0.004, 3.0);
            b.room([-3.0, -3.0, 0.0], [3.0, 1.5, 60.0], 0.35, true);
            for k in 0..8 {
                b.lamp([0.0, -2.9, 4.0 + 8.0 * k as f32], 0.5, false);
            }
            // Outside: the portal's facade, a sunlit ground, and buildings in the distance.
            let ground = b.rect([-80.0, 1.5, 60.0], [160.0, 0.0, 0.0], [0.0, 0.0, 140.0], 1.2, 0.4, 0.05);
            ground.sunlit = true;
            b.block([-40.0, -14.0, 110.0], [-8.0, 1.5, 125.0], 0.5);
            b.block([6.0, -20.0, 120.0], [45.0, 1.5, 135.0], 0.45);
            b.block([-6.0, -6.0, 150.0], [5.0, 1.5, 160.0], 0.55);
            b.scene.sun = Some((V3::new(0.3, -0.7, -0.65).normalize(), 4.0));
            b.scene
        }
        SceneKind::Switch => {
            let mut b = Builder::new(seed, 0.0015, 0.0);
            b.room([-3.0, -1.5, -4.0], [3.0, 1.3, 6.0], 0.6, false);
            // A dim overcast window on the far wall keeps the room visible when the lights go off.
            b.window([1.2, 2.6], [-1.0, 0.3], 5.98, 0.6);
            b.lamp([2.0, -0.4, 5.5], 0.6, false);
            for (x, z) in [(-1.5, -1.0), (1.5, -1.0), (-1.5, 3.0), (1.5, 3.0)] {
                b.lamp([x, -1.4, z], 0.9, true);
            }
            b.scene
        }
        SceneKind::Courtyard => {
            let mut b = Builder::new(seed, 0.35, 4.0);
            let ground = b.rect([-15.0, 1.6, -15.0], [30.0, 0.0, 0.0], [0.0, 0.0, 30.0], 1.0, 0.45, 0.05);
            ground.sunlit = true;
            // Four buildings around the yard, and pillars inside it.
            b.block([-16.0, -9.0, -16.0], [-15.0, 1.6, 16.0], 0.55);
            b.block([15.0, -7.0, -16.0], [16.0, 1.6, 16.0], 0.5);
            b.block([-15.0, -11.0, -16.0], [15.0, 1.6, -15.0], 0.6);
            b.block([-15.0, -6.0, 15.0], [15.0, 1.6, 16.0], 0.5);
            for (x, z) in [(-3.0, -3.0), (3.5, 2.0), (-2.0, 4.5)] {
                b.block([x - 0.6, -2.5, z - 0.6], [x + 0.6, 1.6, z + 0.6], 0.6);
            }
            b.scene.sun = Some((V3::new(0.55, -0.6, 0.58).normalize(), 5.0));
            b.scene
        }
        SceneKind::Parking => {
            // Concrete, dim: a low hall, sparse lamps over the aisle, pillar rows either side; its
            // far wall has the exit (8 m wide) onto a sunlit yard with parked cars and buildings.
            let mut b = Builder::new(seed, 0.02, 3.0);
            b.room([-11.0, -1.6, -1.0], [11.0, 1.3, 30.0], 0.45, true);
            b.wall_with_opening([-11.0, -1.6], [11.0, 1.3], 30.0, [-4.0, 4.0], 0.6, 0.45);
            // 1.5 (5 when the path stayed indoors): the hall 6.5 EV under the yard.
            for k in 0..4 {
                b.lamp([0.0, -1.5, 3.0 + 8.0 * k as f32], 1.5, false);
            }
            let first_pillar = b.scene.rects.len();
            for z in [5.0, 11.0, 17.0, 23.0] {
                for x in [-3.8, 3.8] {
                    b.block([x - 0.3, -1.6, z - 0.3], [x + 0.3, 1.3, z + 0.3], 0.5);
                }
            }
            // Indoors: no skylight on the pillars.
            b.scene.rects[first_pillar..].iter_mut().for_each(|r| r.sunlit = false);
            // Daylight through an opening in the right wall, where the turn looks: at 60 no
            // exposure held both the hall and the opening (Zhang 2024, exposing for the opening,
            // made the hall 64% black, Built-in left the opening 42% white) and every controller
            // lost track there.
            let side = b.rect([10.98, -1.5, 14.0], [0.0, 0.0, 10.0], [0.0, 2.7, 0.0], 0.9, 1.0, 0.4);
            side.emission = 4.0;
            // Outside: sunlit ground, parked cars either side of the lane, buildings around.
            let outdoors = b.scene.rects.len();
            let ground = b.rect([-60.0, 1.3, 30.0], [120.0, 0.0, 0.0], [0.0, 0.0, 90.0], 1.2, 0.4, 0.05);
            ground.sunlit = true;
            for z in [35.0, 41.0, 47.0, 53.0] {
                b.block([-5.3, -0.2, z], [-3.5, 1.3, z + 4.3], 0.5);
                b.block([3.2, -0.2, z + 1.5], [5.0, 1.3, z + 5.8], 0.45);
            }
            b.block([-30.0, -10.0, 32.0], [-12.0, 1.3, 80.0], 0.55);
            b.block([11.0, -8.0, 36.0], [30.0, 1.3, 70.0], 0.5);
            b.block([-10.0, -14.0, 72.0], [12.0, 1.3, 85.0], 0.6);
            // No posters outdoors (their darkest are 3.5 EV under the tiles): with them a held
            // 20 ms, 4 EV over the yard, kept ORB-SLAM3 tracking on the posters alone (99% of
            // the pixels white) and was the best cell at x2.
            b.scene.rects[outdoors..].iter_mut().for_each(|r| r.tex.posters = 0.0);
            b.scene.sun = Some((V3::new(0.3, -0.7, -0.65).normalize(), 4.0));
            // Skylight in the shadows, about 1.9 EV under the sunlit ground: with the hall's fill
            // alone (7.6 EV under) a held 30 ms, right for the hall, tracked the yard by its
            // shadows and was the best cell at x2.
            b.scene.sky_fill = 1.5;
            b.scene
        }
    }
}

impl Scene {
    fn first_hit(&self, o: &V3, d: &V3) -> Option<(usize, f32, f32, f32)> {
        let mut best: Option<(usize, f32, f32, f32)> = None;
        for (i, r) in self.rects.iter().enumerate() {
            if let Some((t, u, v)) = r.hit(o, d) {
                if best.is_none_or(|b| t < b.1) {
                    best = Some((i, t, u, v));
                }
            }
        }
        best
    }

    fn occluded(&self, p: &V3, dir: &V3, skip: usize) -> bool {
        self.rects.iter().enumerate().any(|(i, r)| i != skip && r.emission == 0.0 && r.hit(p, dir).is_some())
    }

    /// Radiance along a ray; `lamps_on` scales the switchable lamps.
    fn radiance(&self, o: &V3, d: &V3, lamps_on: f32) -> f32 {
        let Some((i, t, u, v)) = self.first_hit(o, d) else {
            // Sky: brighter toward the zenith (y is down), with soft clouds.
            let up = (-d.y).max(0.0);
            return self.sky * (0.55 + 0.45 * up) * (0.8 + 0.4 * value_noise(d.x * 6.0, d.z * 6.0, 99));
        };
        let r = &self.rects[i];
        let albedo = r.tex.albedo(u, v);
        if r.emission > 0.0 {
            return r.emission * (0.5 + albedo);
        }
        let p = o + d * t;
        let n = if r.normal.dot(d) > 0.0 { -r.normal } else { r.normal };
        let mut irr = self.ambient;
        for l in &self.lamps {
            let to = l.pos - p;
            let d2 = to.norm_squared().max(0.05);
            let cos = n.dot(&to) / d2.sqrt();
            if cos > 0.0 {
                let k = if l.switchable { lamps_on } else { 1.0 };
                irr += k * l.intensity * cos / d2;
            }
        }
        if r.sunlit {
            irr += self.sky_fill;
            if let Some((sun, e)) = self.sun {
                let cos = n.dot(&sun);
                if cos > 0.0 && !self.occluded(&(p + n * 1e-3), &sun, i) {
                    irr += e * cos;
                }
            }
        }
        albedo * irr
    }
}

/// Scene radiance image for one camera pose (2x2 supersampled).
fn render_radiance(scene: &Scene, cfg: &GeneratorConfig, pose: &Isometry3<f64>, lamps_on: f32) -> Image<f32> {
    let (w, h) = (cfg.width, cfg.height);
    let f = cfg.focal() as f32;
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let rot: nalgebra::Matrix3<f32> = pose.rotation.to_rotation_matrix().matrix().cast();
    let o: V3 = pose.translation.vector.cast();
    let mut img = Image::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (sx, sy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let dc = V3::new((x as f32 + sx - cx) / f, (y as f32 + sy - cy) / f, 1.0);
                let d = (rot * dc).normalize();
                acc += scene.radiance(&o, &d, lamps_on);
            }
            img.data[y * w + x] = acc * 0.25;
        }
    }
    img
}

/// Normalised pixel value recorded for linear sensor value `x` through the response.
fn record(resp: &Response, x: f32) -> f64 {
    resp.inverse((x.max(1e-12) as f64).ln())
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    // Box-Muller; one of the pair is enough here.
    let u1: f32 = rng.gen::<f32>().max(1e-7);
    let u2: f32 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// One generated bracket: images (one per exposure), the pose, and the exposure that brings the
/// noise-free mean intensity to 0.5 (the reference exposure).
pub struct GeneratedBracket {
    pub images: Vec<Image<u16>>,
    pub pose: StampedPose,
    pub expo_ref: Exposure,
}

/// Renders bracket `k` of the sequence.
pub fn render_bracket(cfg: &GeneratorConfig, scene_cache: &SceneCache, k: usize) -> GeneratedBracket {
    let path = cfg.path_brackets.unwrap_or(cfg.brackets).max(cfg.brackets);
    let s = if path > 1 { k as f64 / (path - 1) as f64 } else { 0.0 };
    let pose = camera_pose(cfg.scene, s);
    let lamps_on = match cfg.scene.lights_off() {
        Some((a, b)) if s >= a && s < b => 0.0,
        _ => 1.0,
    };
    let radiance = render_radiance(&scene_cache.scene, cfg, &pose, lamps_on);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (k as u64).wrapping_mul(0x2545_F491_4F6C_DD1D));
    let images = cfg
        .bracket_us
        .iter()
        .map(|&t| {
            let gain = t as f32 * RADIANCE_SCALE;
            let data = radiance
                .data
                .iter()
                .map(|&l| {
                    let x = l * gain;
                    let sigma = (x.max(0.0) / FULL_WELL + READ_NOISE * READ_NOISE).sqrt();
                    let i = record(&cfg.response, x + sigma * gaussian(&mut rng));
                    // 12-bit sensor, stored in the top bits of 16 (like BorealHDR).
                    ((i * 4095.0).round() as u16) << 4
                })
                .collect();
            Image { width: cfg.width, height: cfg.height, data }
        })
        .collect();
    let expo_ref = reference_exposure(&cfg.response, &radiance, 0.5);
    let timestamp = 1000.0 + k as f64 * IMAGE_PERIOD_S * cfg.bracket_us.len() as f64;
    GeneratedBracket { images, pose: StampedPose { timestamp, pose }, expo_ref }
}

/// The exposure (µs at 0 dB) whose noise-free image has mean intensity `target`, by bisection in
/// log exposure on a subsampled radiance image; clamped to [1 µs, 1e7 µs].
fn reference_exposure(resp: &Response, radiance: &Image<f32>, target: f64) -> Exposure {
    let sample: Vec<f32> = radiance.data.iter().step_by(7).copied().collect();
    let mean_at = |t: f64| {
        let gain = (t as f32) * RADIANCE_SCALE;
        sample.iter().map(|&l| record(resp, l * gain)).sum::<f64>() / sample.len() as f64
    };
    let (mut lo, mut hi) = (0.0f64, 7.0f64);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if mean_at(10f64.powf(mid)) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Exposure(10f64.powf(0.5 * (lo + hi)))
}

/// The scene geometry, built once per sequence.
pub struct SceneCache {
    scene: Scene,
}

impl SceneCache {
    pub fn new(cfg: &GeneratorConfig) -> Self {
        SceneCache { scene: build_scene(cfg.scene, cfg.seed) }
    }
}

/// Generates a whole sequence into `out` in the paper's layout, plus `crf.yaml` (the response),
/// `expo_ref.txt`, `groundtruth.txt` (TUM), `camera.txt` (`fx fy cx cy width height`) and
/// `generator.txt` ([`GeneratorConfig::describe`]).
/// `progress` is called once per finished bracket (from worker threads).
pub fn generate(cfg: &GeneratorConfig, out: &Path, progress: &(dyn Fn() + Sync)) -> Result<()> {
    if cfg.brackets == 0 {
        return Err(Error::invalid("brackets", "must be at least 1"));
    }
    if cfg.width < 16 || cfg.height < 16 {
        return Err(Error::invalid("size", format!("{}x{} is too small", cfg.width, cfg.height)));
    }
    let cam_dir = out.join("cam0");
    std::fs::create_dir_all(&cam_dir).map_err(|e| Error::io(&cam_dir, e))?;
    let cache = SceneCache::new(cfg);
    let n_exp = cfg.bracket_us.len();
    let results: Vec<Result<(StampedPose, Exposure)>> = (0..cfg.brackets)
        .into_par_iter()
        .map(|k| {
            let b = render_bracket(cfg, &cache, k);
            for (j, img) in b.images.iter().enumerate() {
                imaging::imageio::write(&cam_dir.join(format!("{:08}.png", k * n_exp + j)), img)?;
            }
            progress();
            Ok((b.pose, b.expo_ref))
        })
        .collect();
    let mut poses = Vec::with_capacity(cfg.brackets);
    let mut cam0 = String::from("# image_id timestamp expo_t_us gain_db\n");
    let mut expo_ref = String::new();
    for (k, r) in results.into_iter().enumerate() {
        let (pose, e) = r?;
        for (j, t) in cfg.bracket_us.iter().enumerate() {
            cam0.push_str(&format!("{} {:.6} {} 0\n", k * n_exp + j, pose.timestamp + j as f64 * IMAGE_PERIOD_S, t));
        }
        expo_ref.push_str(&format!("{:.3}\n", e.0));
        poses.push(pose);
    }
    let f = cfg.focal();
    let files = [
        ("cam0.txt", cam0),
        ("expo_ref.txt", expo_ref),
        ("groundtruth.txt", imaging::trajectory::to_tum(&poses)),
        ("crf.yaml", cfg.response.to_g_func_yaml()),
        ("generator.txt", cfg.describe()),
        (
            "camera.txt",
            format!("{f} {f} {} {} {} {}\n", cfg.width as f64 / 2.0, cfg.height as f64 / 2.0, cfg.width, cfg.height),
        ),
    ];
    for (name, text) in files {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
    }
    Ok(())
}
