//! A fault-injecting TCP proxy of the tests' own, for what this kernel cannot do (no `sch_netem`):
//! it runs inside a host's namespace, listens there, and forwards each connection to an upstream
//! address, adding a fixed one-way delay in each direction, losses, stalls and cuts.
//!
//! Loss on a TCP link is never lost bytes: the kernel retransmits, so the application sees a
//! segment (and everything behind it, head-of-line) arrive one retransmission timeout late. The
//! proxy models exactly that: each chunk it reads is, with probability `loss`, held back an extra
//! `rto` (Linux's minimum RTO, 200 ms), order kept. A stall forwards nothing while the connection
//! stays open (a wedged middlebox, a Wi-Fi dead spot); a cut closes every connection at once
//! (a NAT timeout, a reset), so the client has to dial again.

use rand::{Rng, SeedableRng};
use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

/// What the proxy does to the bytes it forwards, in each direction.
#[derive(Clone, Copy, Debug)]
pub struct Faults {
    /// Added to every chunk, one way.
    pub delay: Duration,
    /// Probability that a chunk waits a retransmission timeout more.
    pub loss: f64,
    pub rto: Duration,
}

impl Faults {
    pub fn delay(ms: u64) -> Faults {
        Faults { delay: Duration::from_millis(ms), loss: 0.0, rto: Duration::from_millis(200) }
    }

    pub fn lossy(self, p: f64) -> Faults {
        Faults { loss: p, ..self }
    }
}

#[derive(Default)]
struct Shared {
    stop: AtomicBool,
    stalled: AtomicBool,
    /// Bumped by `cut`: connections of an older generation close.
    generation: AtomicU64,
    connections: AtomicU64,
    bytes: AtomicU64,
    /// Chunks held back by a simulated loss.
    retransmits: AtomicU64,
}

/// A running proxy; stops (and closes its connections) when dropped.
pub struct Proxy {
    shared: Arc<Shared>,
    listen: String,
}

/// Moves the calling thread into the named network namespace (`ip netns add NAME`); threads it
/// spawns afterwards are born there too, and so are the sockets they open.
fn enter_netns(name: &str) -> std::io::Result<()> {
    let f = std::fs::File::open(format!("/run/netns/{name}"))?;
    // SAFETY: `f` is an open namespace file; setns only changes this thread's namespace.
    let rc = unsafe { libc::setns(std::os::fd::AsRawFd::as_raw_fd(&f), libc::CLONE_NEWNET) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

impl Proxy {
    /// Listens on `listen` (e.g. `127.0.0.1:17447`) inside namespace `netns`, forwarding to
    /// `upstream` as seen from there.
    pub fn start(netns: &str, listen: &str, upstream: &str, faults: Faults, seed: u64) -> Proxy {
        let shared = Arc::new(Shared::default());
        let (ready_tx, ready_rx) = mpsc::channel();
        let (s, ns, l, up) = (shared.clone(), netns.to_string(), listen.to_string(), upstream.to_string());
        std::thread::spawn(move || {
            let listener = enter_netns(&ns).and_then(|()| TcpListener::bind(&l));
            let listener = match listener {
                Ok(x) => {
                    let _ = ready_tx.send(Ok(()));
                    x
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(format!("proxy on {l} in {ns}: {e}")));
                    return;
                }
            };
            listener.set_nonblocking(true).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            while !s.stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((client, _)) => {
                        client.set_nonblocking(false).unwrap();
                        let Ok(server) = TcpStream::connect(&up) else { continue };
                        s.connections.fetch_add(1, Ordering::Relaxed);
                        let generation = s.generation.load(Ordering::Relaxed);
                        for (from, to) in [(&client, &server), (&server, &client)] {
                            let (from, to) = (from.try_clone().unwrap(), to.try_clone().unwrap());
                            pipe(from, to, faults, rng.gen(), generation, s.clone());
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(5))
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        ready_rx.recv().expect("proxy thread").unwrap_or_else(|e| panic!("{e}"));
        Proxy { shared, listen: listen.to_string() }
    }

    /// The endpoint a Zenoh node dials to go through the proxy.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.listen)
    }

    /// Stops forwarding (true) or goes on (false); connections stay open.
    pub fn stall(&self, on: bool) {
        self.shared.stalled.store(on, Ordering::Relaxed);
    }

    /// Closes every open connection at once.
    pub fn cut(&self) {
        self.shared.generation.fetch_add(1, Ordering::Relaxed);
    }

    /// Connections accepted, bytes forwarded, chunks held back by a loss.
    pub fn stats(&self) -> (u64, u64, u64) {
        let s = &self.shared;
        (s.connections.load(Ordering::Relaxed), s.bytes.load(Ordering::Relaxed), s.retransmits.load(Ordering::Relaxed))
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.cut();
    }
}

/// One direction of a connection: a reader stamping each chunk with the time it may leave, a
/// writer sending it then. Either side closing, a cut or the proxy stopping closes both.
fn pipe(mut from: TcpStream, mut to: TcpStream, f: Faults, seed: u64, generation: u64, s: Arc<Shared>) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    let alive = {
        let s = s.clone();
        move || !s.stop.load(Ordering::Relaxed) && s.generation.load(Ordering::Relaxed) == generation
    };
    let alive2 = alive.clone();
    let s2 = s.clone();
    from.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
    std::thread::spawn(move || {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut buf = vec![0u8; 64 * 1024];
        let mut due = Instant::now();
        while alive() {
            match from.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    let mut at = Instant::now() + f.delay;
                    if f.loss > 0.0 && rng.gen::<f64>() < f.loss {
                        at += f.rto;
                        s2.retransmits.fetch_add(1, Ordering::Relaxed);
                    }
                    // Order is kept: nothing overtakes a chunk held back before it.
                    due = due.max(at);
                    if tx.send((due, buf[..n].to_vec())).is_err() {
                        break;
                    }
                }
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(_) => break,
            }
        }
        let _ = from.shutdown(Shutdown::Both);
    });
    std::thread::spawn(move || {
        loop {
            let (due, bytes) = match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(x) => x,
                Err(mpsc::RecvTimeoutError::Timeout) if alive2() => continue,
                Err(_) => break,
            };
            while alive2() {
                let wait = due.saturating_duration_since(Instant::now());
                if s.stalled.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(5));
                } else if wait.is_zero() {
                    break;
                } else {
                    std::thread::sleep(wait.min(Duration::from_millis(5)));
                }
            }
            if !alive2() || to.write_all(&bytes).is_err() {
                break;
            }
            s.bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
        }
        let _ = to.shutdown(Shutdown::Both);
    });
}
