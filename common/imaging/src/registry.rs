//! The classical controllers a command line can name: one row each in `REGISTRY` (name,
//! argument, help, builder), the one table that parsing, display, each binary's `--help` and
//! `expo bench` read, and `ControllerSpec`, the parser every command shares. A new classical
//! controller is its own file (implementing `control::Controller`) and a row here; a test checks
//! that each row's controller calls itself by the row's name.

use crate::control::Controller;
use crate::response::Response;
use crate::{Error, Result};

/// Builds a registered controller for a camera's response, from its argument if it takes one.
pub type Build = fn(Option<&str>, &Response) -> Result<Box<dyn Controller>>;

/// One classical controller a command line can name: a row of [`REGISTRY`].
pub struct Registered {
    /// Its name on a command line (`fixed` for `fixed:<us>`).
    pub name: &'static str,
    /// What follows `name:` for a controller that takes an argument.
    pub arg: Option<&'static str>,
    /// One line for help texts and docs.
    pub help: &'static str,
    /// Builds it for a camera of `response`, with the argument when it takes one (checked here:
    /// parsing builds it once to refuse a bad argument before anything runs).
    pub build: Build,
}

impl Registered {
    /// As a command line writes it: `builtin`, `fixed:<us>`.
    pub fn usage(&self) -> String {
        match self.arg {
            Some(a) => format!("{}:{a}", self.name),
            None => self.name.to_string(),
        }
    }
}

/// Every classical controller, in the order help texts list them: the one table that parsing,
/// display, each binary's `--help` and `expo bench` read. A new controller is its own file and
/// a row here.
pub const REGISTRY: &[Registered] = &[
    Registered {
        name: "builtin",
        arg: None,
        help: "FLIR-like auto-exposure: the mean intensity driven to mid-grey",
        build: |_, _| Ok(Box::new(crate::builtin::BuiltIn::default())),
    },
    Registered {
        name: "shim",
        arg: None,
        help: "Shim, Lee & Kweon 2014: toward the gamma that maximises gradient information",
        build: |_, _| Ok(Box::new(crate::shim::Shim::default())),
    },
    Registered {
        name: "zhang",
        arg: None,
        help: "Zhang, Forster & Scaramuzza 2017: ascends a weighted gradient metric",
        build: |_, r| Ok(Box::new(crate::zhang::Zhang::new(r))),
    },
    Registered {
        name: "zhang24",
        arg: None,
        help: "Zhang et al. 2024: a bracket every 15 frames and at a light step, the best of 40 candidates",
        build: |_, r| Ok(Box::new(crate::zhang24::Zhang24::new(r))),
    },
    Registered {
        name: "kim",
        arg: None,
        help: "Kim, Cho & Kim 2020: exposure and gain by Bayesian optimisation of gradient and entropy",
        build: |_, r| Ok(Box::new(crate::kim::Kim::new(r))),
    },
    Registered {
        name: "fixed",
        arg: Some("<us>"),
        help: "an exposure held at <us> microseconds",
        build: crate::fixed::build,
    },
];

/// The controllers that are not classical, for help texts: a policy file, and the camera
/// node's weights topic.
pub const LEARNED_USAGE: [(&str, &str); 2] = [
    ("policy:<file.safetensors>", "a learned policy from a file"),
    ("topic", "camera_node only: the policy the learner broadcasts (Built-in until one arrives)"),
];

/// Every controller's usage, `|`-separated (`builtin | shim | ... | topic`): help texts' line.
pub fn usage_line() -> String {
    let mut all: Vec<String> = REGISTRY.iter().map(Registered::usage).collect();
    all.extend(LEARNED_USAGE.iter().map(|(u, _)| u.to_string()));
    all.join(" | ")
}

/// A help text naming every controller, one a line, for `--help`.
pub fn help_text(lead: &str) -> String {
    let mut lines = vec![lead.to_string()];
    lines.extend(REGISTRY.iter().map(|r| format!("  {:<28}{}", r.usage(), r.help)));
    lines.extend(LEARNED_USAGE.iter().map(|(u, h)| format!("  {u:<28}{h}")));
    lines.join("\n")
}

/// A controller as a command line names it: a row of [`REGISTRY`] (with its argument),
/// `policy:<file.safetensors>` (a learned policy, built by the policy crates) or `topic` (the
/// camera node following the weights topic). The one parser every command shares.
#[derive(Clone, Debug, PartialEq)]
pub enum ControllerSpec {
    Classical { name: &'static str, arg: Option<String> },
    Policy(std::path::PathBuf),
    Topic,
}

impl std::str::FromStr for ControllerSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        if s == "topic" {
            return Ok(ControllerSpec::Topic);
        }
        if let Some(file) = s.strip_prefix("policy:").filter(|f| !f.is_empty()) {
            return Ok(ControllerSpec::Policy(file.into()));
        }
        let (name, arg) = match s.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (s, None),
        };
        let known = || format!("unknown controller `{s}`; known: {}", usage_line().replace(" | ", ", "));
        let r = REGISTRY.iter().find(|r| r.name == name).ok_or_else(|| Error::invalid("controller", known()))?;
        match (r.arg, arg) {
            (None, None) => {}
            (Some(_), Some(_)) => {
                (r.build)(arg, &Response::linear())?;
            }
            (None, Some(_)) => {
                return Err(Error::invalid("controller", format!("`{s}`: {name} takes no argument")));
            }
            (Some(a), None) => {
                return Err(Error::invalid("controller", format!("`{s}`: expected {name}:{a}")));
            }
        }
        Ok(ControllerSpec::Classical { name: r.name, arg: arg.map(str::to_string) })
    }
}

impl std::fmt::Display for ControllerSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ControllerSpec::Classical { name, arg: None } => write!(f, "{name}"),
            ControllerSpec::Classical { name, arg: Some(a) } => write!(f, "{name}:{a}"),
            ControllerSpec::Policy(p) => write!(f, "policy:{}", p.display()),
            ControllerSpec::Topic => write!(f, "topic"),
        }
    }
}

impl ControllerSpec {
    /// The classical controller this names; `None` for a policy or the topic.
    pub fn classical(&self, response: &Response) -> Option<Box<dyn Controller>> {
        let ControllerSpec::Classical { name, arg } = self else { return None };
        let r = REGISTRY.iter().find(|r| r.name == *name)?;
        // The argument was checked when the spec was parsed.
        (r.build)(arg.as_deref(), response).ok()
    }
}

/// A classical controller from its command-line name (a row of [`REGISTRY`]).
pub fn classical(spec: &str, response: &Response) -> Result<Box<dyn Controller>> {
    let s: ControllerSpec = spec.parse()?;
    s.classical(response).ok_or_else(|| Error::invalid("controller", format!("`{spec}` is not a classical controller")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row as a command line writes it, an argument of 2500 where it takes one.
    fn written(c: &Registered) -> String {
        match c.arg {
            Some(_) => format!("{}:2500", c.name),
            None => c.name.to_string(),
        }
    }

    #[test]
    fn unknown_controllers_are_named() {
        let r = Response::linear();
        let e = classical("magic", &r).err().unwrap().to_string();
        assert!(e.contains("unknown controller `magic`"), "{e}");
        assert!(classical("fixed:abc", &r).is_err());
        assert!(classical("fixed:-3", &r).is_err());
        assert!(classical("fixed:2500", &r).is_ok());
        assert!(classical("fixed", &r).is_err() && classical("builtin:3", &r).is_err());
    }

    #[test]
    fn every_registered_controller_parses_builds_and_prints_as_written() {
        let r = Response::linear();
        for c in REGISTRY {
            let text = written(c);
            let spec: ControllerSpec = text.parse().unwrap();
            assert_eq!(spec.to_string(), text);
            assert!(spec.classical(&r).is_some(), "{text} builds");
            assert!(usage_line().contains(&c.usage()) && help_text("x").contains(c.help));
        }
        assert_eq!("topic".parse::<ControllerSpec>().unwrap(), ControllerSpec::Topic);
        assert!(matches!("policy:a.safetensors".parse::<ControllerSpec>().unwrap(), ControllerSpec::Policy(_)));
    }

    #[test]
    fn every_row_builds_a_controller_that_calls_itself_by_the_rows_name() {
        let r = Response::linear();
        for c in REGISTRY {
            let text = written(c);
            let built = (c.build)(c.arg.map(|_| "2500"), &r).unwrap();
            // `name()` is what tables and telemetry print: the command line's spelling.
            assert_eq!(built.name(), text, "the row `{}` builds a controller named otherwise", c.name);
        }
        let mut names: Vec<&str> = REGISTRY.iter().map(|c| c.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), REGISTRY.len(), "two rows share a name");
    }
}
