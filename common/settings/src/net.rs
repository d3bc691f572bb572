//! The actor's architecture (Sect. IV-B of the paper) as sizes and named parameter shapes, the
//! reference's names, so its released actors load here and ours load there. A setting (the
//! launch file's `[train.sac.net]`) that the policy runtime (`policy::net`) names as well:
//!
//! ```text
//! encoder: conv1 8x8/4 (32) - conv2 4x4/2 (64) - conv3 3x3/1 (64), ReLU, flatten (3136 at 84x84)
//! actor:   cnn.* ; l1 3136->512 ; l2 512->512 ; mean_layer, log_std_layer 512->1
//! critic:  cnn_1.*, l1_1 (3136+1)->512, l1_2, l1_3 512->512, l1_4 512->1 ; the same as cnn_2, l2_*
//! ```

use imaging::{Error, Result};
use serde::{Deserialize, Serialize};

/// Architecture sizes; the paper's are the defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetConfig {
    /// Side of the square input frames, pixels.
    pub input: usize,
    /// Frames stacked as input channels.
    pub frames: usize,
    /// Output channels of the three convolutions.
    pub channels: [usize; 3],
    /// Width of the hidden fully connected layers.
    pub hidden: usize,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig { input: 84, frames: 4, channels: [32, 64, 64], hidden: 512 }
    }
}

/// Largest input side accepted, pixels (the paper's is 84).
pub const MAX_INPUT: usize = 1024;
/// Most frames in a stack (the paper's is 4).
pub const MAX_FRAMES: usize = 16;
/// Most output channels of one convolution (the paper's largest is 64).
pub const MAX_CHANNELS: usize = 1024;
/// Widest hidden layer (the paper's is 512).
pub const MAX_HIDDEN: usize = 8192;
/// Most actor parameters (the paper's actor has 1.9 M; this is 256 MB of float32).
pub const MAX_ACTOR_PARAMS: usize = 1 << 26;

impl NetConfig {
    /// Flattened encoder output size (3136 for the paper's sizes).
    pub fn feature_size(&self) -> Result<usize> {
        self.check_bounds()?;
        let after = |n: usize, k: usize, s: usize| if n >= k { Some((n - k) / s + 1) } else { None };
        let side =
            after(self.input, 8, 4).and_then(|n| after(n, 4, 2)).and_then(|n| after(n, 3, 1)).ok_or_else(|| {
                Error::invalid(
                    "net.input",
                    format!("{} px is too small for the 8/4, 4/2, 3/1 convolutions (at least 36)", self.input),
                )
            })?;
        Ok(self.channels[2] * side * side)
    }

    /// Each size within its bound (`MAX_*`), before any size is multiplied by another.
    fn check_bounds(&self) -> Result<()> {
        if self.frames == 0 || self.hidden == 0 || self.channels.contains(&0) {
            return Err(Error::invalid("net", "frames, channels and hidden must be positive"));
        }
        for (field, v, max) in [
            ("net.input", self.input, MAX_INPUT),
            ("net.frames", self.frames, MAX_FRAMES),
            ("net.channels", self.channels.into_iter().max().unwrap_or(0), MAX_CHANNELS),
            ("net.hidden", self.hidden, MAX_HIDDEN),
        ] {
            if v > max {
                return Err(Error::invalid(field, format!("{v} is more than the most accepted, {max}")));
            }
        }
        Ok(())
    }

    /// Sizes positive and bounded, the input large enough, the actor at most
    /// `MAX_ACTOR_PARAMS` parameters: what every weights file, message and launch file is held to
    /// before anything is allocated for it.
    pub fn validate(&self) -> Result<()> {
        self.check_bounds()?;
        let params = self.actor_params()?;
        if params > MAX_ACTOR_PARAMS {
            return Err(Error::invalid(
                "net",
                format!("an actor of {params} parameters is more than the most accepted, {MAX_ACTOR_PARAMS}"),
            ));
        }
        Ok(())
    }

    /// Parameters in the actor (the bounds make every product fit).
    pub fn actor_params(&self) -> Result<usize> {
        Ok(self.actor_shapes()?.iter().map(|(_, s)| s.iter().product::<i64>() as usize).sum())
    }

    /// Values in one stack of input frames (`frames * input^2`).
    pub fn stack_len(&self) -> usize {
        self.frames * self.input * self.input
    }

    /// Refuses a stack of `len` values unless it is one this network takes.
    pub fn check_stack(&self, len: usize) -> Result<()> {
        if len != self.stack_len() {
            return Err(Error::invalid(
                "stack",
                format!("{len} values; this policy takes {} frames of {}x{}", self.frames, self.input, self.input),
            ));
        }
        Ok(())
    }

    /// Names and shapes of the actor's parameters, in a fixed order.
    pub fn actor_shapes(&self) -> Result<Vec<(String, Vec<i64>)>> {
        let mut v = encoder_shapes(self, "cnn");
        let f = self.feature_size()? as i64;
        let h = self.hidden as i64;
        linear_shapes(&mut v, "l1", f, h);
        linear_shapes(&mut v, "l2", h, h);
        linear_shapes(&mut v, "mean_layer", h, 1);
        linear_shapes(&mut v, "log_std_layer", h, 1);
        Ok(v)
    }

    /// Names and shapes of the twin critic's parameters, in a fixed order.
    pub fn critic_shapes(&self) -> Result<Vec<(String, Vec<i64>)>> {
        let f = self.feature_size()? as i64;
        let h = self.hidden as i64;
        let mut v = Vec::new();
        for q in 1..=2 {
            v.extend(encoder_shapes(self, &format!("cnn_{q}")));
            linear_shapes(&mut v, &format!("l{q}_1"), f + 1, h);
            linear_shapes(&mut v, &format!("l{q}_2"), h, h);
            linear_shapes(&mut v, &format!("l{q}_3"), h, h);
            linear_shapes(&mut v, &format!("l{q}_4"), h, 1);
        }
        Ok(v)
    }
}

fn encoder_shapes(c: &NetConfig, prefix: &str) -> Vec<(String, Vec<i64>)> {
    let [c1, c2, c3] = c.channels.map(|x| x as i64);
    let f = c.frames as i64;
    vec![
        (format!("{prefix}.conv1.weight"), vec![c1, f, 8, 8]),
        (format!("{prefix}.conv1.bias"), vec![c1]),
        (format!("{prefix}.conv2.weight"), vec![c2, c1, 4, 4]),
        (format!("{prefix}.conv2.bias"), vec![c2]),
        (format!("{prefix}.conv3.weight"), vec![c3, c2, 3, 3]),
        (format!("{prefix}.conv3.bias"), vec![c3]),
    ]
}

fn linear_shapes(v: &mut Vec<(String, Vec<i64>)>, name: &str, fan_in: i64, out: i64) {
    v.push((format!("{name}.weight"), vec![out, fan_in]));
    v.push((format!("{name}.bias"), vec![out]));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_network_is_valid_and_zero_or_huge_sizes_are_named() {
        let paper = NetConfig::default();
        paper.validate().unwrap();
        assert_eq!(paper.feature_size().unwrap(), 3136);
        let bad = |n: NetConfig, want: &str| {
            let e = n.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{n:?}: {e}");
        };
        bad(NetConfig { frames: 0, ..paper.clone() }, "positive");
        bad(NetConfig { hidden: 0, ..paper.clone() }, "positive");
        bad(NetConfig { channels: [32, 0, 64], ..paper.clone() }, "positive");
        bad(NetConfig { input: 35, ..paper.clone() }, "net.input");
        bad(NetConfig { input: usize::MAX, ..paper.clone() }, "net.input");
        bad(NetConfig { frames: 1 << 40, ..paper.clone() }, "net.frames");
        bad(NetConfig { channels: [32, 64, usize::MAX], ..paper.clone() }, "net.channels");
        bad(NetConfig { hidden: usize::MAX / 2, ..paper.clone() }, "net.hidden");
        // Each size within bounds, the product not.
        bad(NetConfig { input: 1024, channels: [64, 64, 1024], hidden: 8192, ..paper.clone() }, "parameters");
        // The size helpers never overflow on what validate refuses.
        assert!(NetConfig { input: usize::MAX, ..paper }.feature_size().is_err());
    }
}
