//! Separate hosts on one machine: Linux network namespaces joined by a bridge (in a switch
//! namespace of its own: the machine's own network is never touched), addresses from the
//! benchmarking range 198.18.0.0/15, nothing routed off the machine. `Bed` makes them and always
//! removes them (on drop, also when the caller fails; a bed left by a killed process is removed by
//! the next one). Needs root and iproute2. The test bed of `tests/netbed.rs` and of
//! `expo bench cluster`.

use std::path::Path;
use std::process::{Child, Command, Stdio};

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("ip {args:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// Namespaces of beds whose test process is gone.
fn remove_stale_beds() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else { return };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(pid) =
            name.strip_prefix("expo-").and_then(|r| r.split('-').next()).and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// A bed of hosts, `hosts[i]` at 198.18.0.(i+1)/24.
pub struct Bed {
    prefix: String,
    hosts: Vec<String>,
    procs: Vec<Child>,
}

impl Bed {
    /// Makes the hosts (and a switch); an error says what `ip` refused (it needs root).
    pub fn new(tag: &str, hosts: &[&str]) -> anyhow::Result<Bed> {
        remove_stale_beds();
        let prefix = format!("expo-{}-{tag}", std::process::id());
        let mut bed = Bed { prefix, hosts: hosts.iter().map(|h| h.to_string()).collect(), procs: Vec::new() };
        // On failure the half-made bed is dropped, and so removed.
        bed.build().map_err(|e| anyhow::anyhow!("building the test bed (needs root and iproute2): {e}"))?;
        Ok(bed)
    }

    /// The network namespace of `host` (`ip netns exec` it to run there).
    pub fn ns(&self, host: &str) -> String {
        format!("{}-{host}", self.prefix)
    }

    fn build(&mut self) -> Result<(), String> {
        let sw = self.ns("sw");
        ip(&["netns", "add", &sw])?;
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &sw, "link", "set", "br0", "up"])?;
        for (i, h) in self.hosts.clone().iter().enumerate() {
            let ns = self.ns(h);
            let (inner, outer) = ("eth0".to_string(), format!("p{i}"));
            ip(&["netns", "add", &ns])?;
            ip(&["link", "add", &inner, "netns", &ns, "type", "veth", "peer", "name", &outer, "netns", &sw])?;
            ip(&["-n", &ns, "addr", "add", &format!("{}/24", self.addr(h)), "dev", &inner])?;
            ip(&["-n", &ns, "link", "set", &inner, "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
            ip(&["-n", &sw, "link", "set", &outer, "master", "br0"])?;
            ip(&["-n", &sw, "link", "set", &outer, "up"])?;
        }
        Ok(())
    }

    /// The host's address.
    pub fn addr(&self, host: &str) -> String {
        let i = self.hosts.iter().position(|h| h == host).unwrap_or_else(|| panic!("no host {host}"));
        format!("198.18.0.{}", i + 1)
    }

    /// Starts `program args` on `host`, its output to `log`; killed when the bed goes.
    pub fn spawn(&mut self, host: &str, program: &Path, args: &[&str], log: &Path) -> usize {
        self.try_spawn(host, program, args, log).unwrap_or_else(|e| panic!("{e:#}"))
    }

    /// `spawn`, an error instead of a panic.
    pub fn try_spawn(&mut self, host: &str, program: &Path, args: &[&str], log: &Path) -> anyhow::Result<usize> {
        use anyhow::Context;
        let f = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let child = Command::new("ip")
            .args(["netns", "exec", &self.ns(host)])
            .arg(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            .spawn()
            .with_context(|| format!("ip netns exec {} {}", self.ns(host), program.display()))?;
        self.procs.push(child);
        Ok(self.procs.len() - 1)
    }

    /// Bytes `host` has sent on its link so far (its veth's counter).
    pub fn tx_bytes(&self, host: &str) -> u64 {
        let o = self.run(host, Path::new("cat"), &["/sys/class/net/eth0/statistics/tx_bytes"]);
        String::from_utf8_lossy(&o.stdout).trim().parse().unwrap_or(0)
    }

    /// Runs `program args` on `host` to the end, its stdout.
    pub fn run(&self, host: &str, program: &Path, args: &[&str]) -> std::process::Output {
        Command::new("ip")
            .args(["netns", "exec", &self.ns(host)])
            .arg(program)
            .args(args)
            .output()
            .expect("ip netns exec")
    }

    /// Kills process `k` (a host's program crashing).
    pub fn kill(&mut self, k: usize) {
        let _ = self.procs[k].kill();
        let _ = self.procs[k].wait();
    }

    /// Takes a host's link down (a partition) or up again.
    pub fn link(&self, host: &str, up: bool) -> anyhow::Result<()> {
        ip(&["-n", &self.ns(host), "link", "set", "eth0", if up { "up" } else { "down" }]).map_err(anyhow::Error::msg)
    }

    /// Caps `host`'s link to `rate` (tc's units: `20mbit`) both ways, a token bucket on each end
    /// of its veth pair (this kernel has `tbf`, not `netem`).
    pub fn shape(&self, host: &str, rate: &str) -> anyhow::Result<()> {
        let i = self.hosts.iter().position(|h| h == host).ok_or_else(|| anyhow::anyhow!("no host {host}"))?;
        for (ns, dev) in [(self.ns(host), "eth0".to_string()), (self.ns("sw"), format!("p{i}"))] {
            let out = Command::new("tc")
                .args(["-n", &ns, "qdisc", "add", "dev", &dev, "root", "tbf", "rate", rate])
                .args(["burst", "32kbit", "latency", "400ms"])
                .output()
                .map_err(|e| anyhow::anyhow!("tc: {e}"))?;
            anyhow::ensure!(out.status.success(), "tc tbf on {host}: {}", String::from_utf8_lossy(&out.stderr).trim());
        }
        Ok(())
    }

    /// Whether process `k` has exited, and how.
    pub fn exited(&mut self, k: usize) -> Option<std::process::ExitStatus> {
        self.procs[k].try_wait().ok().flatten()
    }
}

impl Drop for Bed {
    fn drop(&mut self) {
        for p in &mut self.procs {
            let _ = p.kill();
            let _ = p.wait();
        }
        // Deleting a namespace deletes its end of each veth pair, and so the pair.
        for h in self.hosts.iter().chain(std::iter::once(&"sw".to_string())) {
            let _ = ip(&["netns", "del", &format!("{}-{h}", self.prefix)]);
        }
    }
}
