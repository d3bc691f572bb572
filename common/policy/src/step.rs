//! The camera's per-frame control computation, camera-independent: a frame in, the next
//! exposure out, through a policy when one is loaded (what `control_step_ms` times).

use crate::PolicyController as Policy;
use imaging::dataset::Bracket;
use imaging::image::{resize_into, Interpolation};
use imaging::{
    builtin::BuiltIn,
    control::{Allocation, Controller, Observation},
};
use imaging::{Exposure, ExposureBounds, Image, Result};

/// Below this (16-bit; level 2 of 255) a pixel is under-exposed.
const UNDER_16: u16 = 2 * 257;
/// Above this (16-bit; level 253 of 255) a pixel is over-exposed.
const OVER_16: u16 = 253 * 257;
/// The classical controllers' working resolution (the training environment's).
const WORK_SIZE: (usize, usize) = (256, 192);

/// The per-frame computation, camera-independent (and what `control_step_ms` times).
pub struct ControlStep {
    pub alloc: Allocation,
    pub bounds: ExposureBounds,
    small16: Image<u16>,
    work: Image<u16>,
    stack: Vec<f32>,
    frames: usize,
    side: usize,
    started: bool,
    fallback: BuiltIn,
    classical: Option<Box<dyn Controller>>,
}

/// What one step saw and chose.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepOut {
    pub time_us: f64,
    pub gain_db: f64,
    pub mean: f64,
    pub under: f64,
    pub over: f64,
}

impl ControlStep {
    /// A stack of `frames` (at least one) frames of `side` x `side`.
    pub fn new(alloc: Allocation, classical: Option<Box<dyn Controller>>, side: usize, frames: usize) -> Self {
        let frames = frames.max(1);
        ControlStep {
            alloc,
            bounds: ExposureBounds {
                min: alloc.min_time_us,
                max: alloc.max_time_us * 10f64.powf(alloc.max_gain_db / 20.0),
            },
            small16: Image::new(side, side),
            work: Image::new(WORK_SIZE.0, WORK_SIZE.1),
            stack: vec![0.0; frames * side * side],
            frames,
            side,
            started: false,
            fallback: BuiltIn::default(),
            classical,
        }
    }

    /// The network's side and stack depth must match a policy before it runs here.
    pub fn fits(&self, p: &Policy) -> bool {
        p.net.input == self.side && p.net.frames == self.frames
    }

    /// The newest frame at the network's size, 8-bit (the preview).
    pub fn preview(&self) -> (usize, Vec<u8>) {
        (self.side, self.small16.data.iter().map(|&v| imaging::image::level8(v)).collect())
    }

    /// Rebuilds the stack for a policy of another input size (it refills from the next frame).
    pub fn refit(&mut self, side: usize, frames: usize) {
        let frames = frames.max(1);
        self.small16 = Image::new(side, side);
        self.stack = vec![0.0; frames * side * side];
        (self.side, self.frames, self.started) = (side, frames, false);
    }

    /// Whether the classical controller wants a bracket before its next decision (Zhang 2024);
    /// never with a policy loaded. Only a controller that takes brackets pays for the frame at
    /// the working size here (`step` makes it again).
    pub fn wants_bracket(&mut self, frame: &Image<u16>, policy: bool) -> Result<bool> {
        match (&self.classical, policy) {
            (Some(c), false) if c.takes_brackets() => {
                resize_into(frame, &mut self.work, Interpolation::Linear)?;
                Ok(c.wants_bracket(&self.work))
            }
            _ => Ok(false),
        }
    }

    /// Takes a bracket's frame at the classical controllers' working size (as `bracket` for
    /// [`ControlStep::step_with`] wants it).
    pub fn bracket_frame(&self, frame: &Image<u16>) -> Result<Image<u16>> {
        let mut out = Image::new(WORK_SIZE.0, WORK_SIZE.1);
        resize_into(frame, &mut out, Interpolation::Linear)?;
        Ok(out)
    }

    /// One frame in, the next exposure (time, gain) out. `policy` when one is loaded.
    pub fn step(&mut self, frame: &Image<u16>, e: Exposure, policy: Option<&mut Policy>) -> Result<StepOut> {
        self.step_with(frame, e, policy, None)
    }

    /// [`ControlStep::step`] with the bracket just captured (frames at the working size), for a
    /// classical controller that asked for one.
    pub fn step_with(
        &mut self,
        frame: &Image<u16>,
        e: Exposure,
        policy: Option<&mut Policy>,
        bracket: Option<&Bracket>,
    ) -> Result<StepOut> {
        resize_into(frame, &mut self.small16, Interpolation::Linear)?;
        let n = self.side * self.side;
        let (mut sum, mut under, mut over) = (0u64, 0usize, 0usize);
        for &v in &self.small16.data {
            sum += v as u64;
            under += (v < UNDER_16) as usize;
            over += (v > OVER_16) as usize;
        }
        // Shift the stack one frame older, newest last; the first frame fills it all.
        if self.started {
            self.stack.copy_within(n.., 0);
        }
        let newest = self.stack.len() - n;
        for (d, &s) in self.stack[newest..].iter_mut().zip(&self.small16.data) {
            *d = s as f32 * (1.0 / 65535.0);
        }
        if !self.started {
            for k in 0..self.frames.saturating_sub(1) {
                self.stack.copy_within(newest.., k * n);
            }
            self.started = true;
        }
        let next = match (policy, &mut self.classical) {
            (Some(p), _) => {
                let a = p.action(&self.stack)?;
                self.bounds.step(e, a as f64)
            }
            (None, c) => {
                resize_into(frame, &mut self.work, Interpolation::Linear)?;
                let obs = Observation { frame: &self.work, stack: &self.stack, bracket };
                match c {
                    Some(c) => c.next_exposure(&obs, e),
                    None => self.fallback.next_exposure(&obs, e),
                }
            }
        };
        let (time_us, gain_db) = self.alloc.split(next);
        Ok(StepOut {
            time_us,
            gain_db,
            mean: sum as f64 / (n as f64 * 65535.0),
            under: under as f64 / n as f64,
            over: over as f64 / n as f64,
        })
    }
}
