//! Fixed: an exposure held, `fixed:<us>` on a command line.

use crate::control::{Controller, Observation};
use crate::response::Response;
use crate::{Error, Exposure, Result};

/// A fixed exposure.
pub struct Fixed(pub Exposure);

impl Controller for Fixed {
    fn name(&self) -> String {
        format!("fixed:{}", self.0 .0)
    }
    fn next_exposure(&mut self, _: &Observation, _: Exposure) -> Exposure {
        self.0
    }
}

/// `fixed:<us>` of the registry: the argument parsed and checked.
pub fn build(arg: Option<&str>, _: &Response) -> Result<Box<dyn Controller>> {
    let s = arg.unwrap_or_default();
    let us: f64 =
        s.parse().map_err(|_| Error::invalid("controller", format!("`fixed:{s}`: expected fixed:<exposure in µs>")))?;
    if !(us.is_finite() && us > 0.0) {
        return Err(Error::invalid("controller", format!("`fixed:{s}`: the exposure must be positive")));
    }
    Ok(Box::new(Fixed(Exposure(us))))
}
