//! A policy served over TCP, so that the machine at the rig can roll out a policy that runs on
//! another (a GPU server): `crease policy serve` answers chunk requests with [`serve`], and
//! [`RemotePolicy`] asks them, each with a deadline, as a [`ChunkPolicy`] like a local one. A
//! request that misses its deadline is an error: the runner stops acting and the control loop
//! holds the arms, as it does when a local inference fails.
//!
//! # Protocol
//! Frames are a 4-byte big-endian length and that many bytes. On connecting, the server sends a
//! JSON [`Hello`] (what the policy reads and acts). A request is two frames: a JSON
//! [`ActRequest`] (the window's states, each image's size, the starting noise) and the images'
//! bytes back to back; the answer is one JSON [`ActAnswer`] frame.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::diffusion_policy::{DiffusionPolicy, Image, ObservationStep};
use crate::runner::ChunkPolicy;
use crate::{PolicyConfig, Precision};

/// The largest frame either side accepts: three 640x480 cameras over two steps fit many times.
const MAX_FRAME: usize = 64 << 20;
/// How long connecting and the greeting may take, whatever a chunk's deadline.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(30);

/// What the server says first.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Hello {
    pub policy: PolicyConfig,
    /// The checkpoint it serves, as the server names it.
    pub checkpoint: String,
    pub precision: Precision,
}

/// One chunk request: the observation window and the starting noise (1 x H x Da, row-major).
#[derive(Debug, Serialize, Deserialize)]
struct ActRequest {
    states: Vec<Vec<f64>>,
    /// Per step, each camera's image width and height; the bytes follow in the next frame.
    images: Vec<Vec<[usize; 2]>>,
    noise: Vec<f32>,
}

/// The answer to an [`ActRequest`].
#[derive(Debug, Serialize, Deserialize)]
enum ActAnswer {
    /// The executed actions, unnormalised.
    Actions(Vec<Vec<f64>>),
    /// Why the server could not act (an observation the policy cannot read).
    Error(String),
}

/// Serves `policy` to every client of `listener`, one thread per connection and one inference
/// at a time, until the listener fails.
pub fn serve(listener: TcpListener, policy: DiffusionPolicy, checkpoint: String) -> Result<()> {
    let hello = Hello {
        policy: policy.config.clone(),
        precision: policy.inference_precision(),
        checkpoint,
    };
    let policy = Arc::new(Mutex::new(policy));
    for stream in listener.incoming() {
        let stream = stream.context("accepting a connection")?;
        let (policy, hello) = (policy.clone(), hello.clone());
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map_or("?".into(), |a| a.to_string());
            if let Err(error) = answer(stream, &policy, &hello) {
                eprintln!("policy client {peer}: {error:#}");
            }
        });
    }
    Ok(())
}

/// Answers one client's requests until it hangs up.
fn answer(mut stream: TcpStream, policy: &Mutex<DiffusionPolicy>, hello: &Hello) -> Result<()> {
    stream.set_nodelay(true)?;
    write_frame(&mut stream, &serde_json::to_vec(hello)?)?;
    loop {
        let Some(header) = read_frame(&mut stream).transpose() else {
            return Ok(());
        };
        let request: ActRequest = serde_json::from_slice(&header?).context("a request")?;
        let pixels = read_frame(&mut stream)?.context("the request's images")?;
        let answer = match act(policy, request, pixels) {
            Ok(actions) => ActAnswer::Actions(actions),
            Err(error) => ActAnswer::Error(format!("{error:#}")),
        };
        write_frame(&mut stream, &serde_json::to_vec(&answer)?)?;
    }
}

fn act(
    policy: &Mutex<DiffusionPolicy>,
    request: ActRequest,
    pixels: Vec<u8>,
) -> Result<Vec<Vec<f64>>> {
    let mut bytes = pixels.as_slice();
    let mut window = Vec::with_capacity(request.states.len());
    for (state, sizes) in request.states.into_iter().zip(request.images) {
        let mut images = Vec::with_capacity(sizes.len());
        for [width, height] in sizes {
            let len = width * height * 3;
            if bytes.len() < len {
                bail!("the request's images hold fewer bytes than their sizes say");
            }
            let (rgb, rest) = bytes.split_at(len);
            images.push(Image {
                width,
                height,
                rgb: rgb.to_vec(),
            });
            bytes = rest;
        }
        window.push(ObservationStep { state, images });
    }
    let policy = policy.lock().unwrap_or_else(|e| e.into_inner());
    let config = &policy.config;
    let shape = [1, config.horizon as i64, config.action_dim as i64];
    if request.noise.len() != (shape[1] * shape[2]) as usize {
        bail!(
            "noise of {} values for a {shape:?} chunk",
            request.noise.len()
        );
    }
    let noise = Tensor::from_slice(&request.noise).view(shape);
    tch::no_grad(|| policy.act_from_noise(&window, noise))
}

/// A policy on another machine, asked over TCP.
pub struct RemotePolicy {
    address: String,
    hello: Hello,
    stream: Mutex<TcpStream>,
    deadline: Duration,
}

impl RemotePolicy {
    /// Connects to `address` and reads what it serves; every chunk must come within `deadline`.
    pub fn connect(address: &str, deadline: Duration) -> Result<RemotePolicy> {
        let target = (address.to_socket_addrs())
            .with_context(|| format!("{address} is not a HOST:PORT"))?
            .next()
            .with_context(|| format!("{address} resolves to no address"))?;
        let mut stream = TcpStream::connect_timeout(&target, CONNECT_TIMEOUT)
            .with_context(|| format!("connecting to the policy server at {address}"))?;
        stream.set_nodelay(true)?;
        stream.set_read_timeout(Some(CONNECT_TIMEOUT))?;
        let hello = read_frame(&mut stream)
            .and_then(|frame| frame.context("the server hung up"))
            .with_context(|| format!("{address}: no greeting within {CONNECT_TIMEOUT:?}"))?;
        let hello: Hello = serde_json::from_slice(&hello)
            .with_context(|| format!("{address} is not a crease policy server"))?;
        stream.set_read_timeout(Some(deadline))?;
        Ok(RemotePolicy {
            address: address.to_string(),
            hello,
            stream: Mutex::new(stream),
            deadline,
        })
    }

    /// What the server said it serves.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    fn ask(&self, window: &[ObservationStep], noise: Tensor) -> Result<Vec<Vec<f64>>> {
        let request = ActRequest {
            states: window.iter().map(|s| s.state.clone()).collect(),
            images: (window.iter())
                .map(|s| s.images.iter().map(|i| [i.width, i.height]).collect())
                .collect(),
            noise: Vec::try_from(noise.flatten(0, -1).to_kind(tch::Kind::Float))?,
        };
        let pixels: Vec<u8> = (window.iter())
            .flat_map(|s| s.images.iter().flat_map(|i| i.rgb.iter().copied()))
            .collect();
        let mut stream = self.stream.lock().unwrap_or_else(|e| e.into_inner());
        write_frame(&mut stream, &serde_json::to_vec(&request)?)?;
        write_frame(&mut stream, &pixels)?;
        let answer = read_frame(&mut stream)?.context("the server hung up")?;
        match serde_json::from_slice(&answer)? {
            ActAnswer::Actions(actions) => Ok(actions),
            ActAnswer::Error(error) => bail!("the server could not act: {error}"),
        }
    }
}

impl ChunkPolicy for RemotePolicy {
    fn config(&self) -> &PolicyConfig {
        &self.hello.policy
    }

    fn act_from_noise(&self, window: &[ObservationStep], noise: Tensor) -> Result<Vec<Vec<f64>>> {
        self.ask(window, noise).with_context(|| {
            format!(
                "policy server {} (deadline {} ms)",
                self.address,
                self.deadline.as_millis()
            )
        })
    }
}

fn write_frame(stream: &mut TcpStream, bytes: &[u8]) -> Result<()> {
    stream.write_all(&(bytes.len() as u32).to_be_bytes())?;
    stream.write_all(bytes)?;
    Ok(())
}

/// The next frame; `None` when the peer closed the connection between frames. A timeout is an
/// error that says so.
fn read_frame(stream: &mut TcpStream) -> Result<Option<Vec<u8>>> {
    let mut length = [0u8; 4];
    match stream.read_exact(&mut length) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            bail!("no answer within the deadline")
        }
        Err(e) => return Err(e.into()),
    }
    let length = u32::from_be_bytes(length) as usize;
    if length > MAX_FRAME {
        bail!("a frame of {length} bytes, more than the {MAX_FRAME} allowed");
    }
    let mut frame = vec![0; length];
    stream.read_exact(&mut frame).map_err(|e| match e.kind() {
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
            anyhow::anyhow!("no answer within the deadline")
        }
        _ => e.into(),
    })?;
    Ok(Some(frame))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::{tiny_policy, tiny_window};

    /// Serves a copy of `policy` (the same weights) on a free port.
    fn server(policy: &DiffusionPolicy) -> String {
        let mut copy = tiny_policy();
        copy.network.vs.copy(&policy.network.vs).unwrap();
        copy.ema.vs.copy(&policy.ema.vs).unwrap();
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap().to_string();
        std::thread::spawn(move || serve(listener, copy, "tiny".into()));
        address
    }

    #[test]
    fn a_served_policy_acts_as_the_same_policy_here() {
        let local = tiny_policy();
        let address = server(&local);
        // Generous: a loaded CI host may take seconds per inference.
        let remote = RemotePolicy::connect(&address, Duration::from_secs(60)).unwrap();
        assert_eq!(remote.config(), &local.config);
        assert_eq!(remote.hello().checkpoint, "tiny");
        let window = tiny_window(&local.config);
        let shape = [
            1,
            local.config.horizon as i64,
            local.config.action_dim as i64,
        ];
        let noise = Tensor::randn(shape, (tch::Kind::Float, tch::Device::Cpu));
        let here = local.act_from_noise(&window, noise.copy()).unwrap();
        let there = ChunkPolicy::act_from_noise(&remote, &window, noise)
            .map_err(|e| format!("{e:#}"))
            .unwrap();
        // JSON carries the actions to the last bit or one past it (serde_json's fast parser).
        let largest = (here.iter().flatten().zip(there.iter().flatten()))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(here.len() == there.len() && largest < 1e-12, "{largest}");
        // An observation the policy cannot read is the server's error, told to the client.
        let error = ChunkPolicy::act_from_noise(
            &remote,
            &window[..1],
            Tensor::zeros(shape, (tch::Kind::Float, tch::Device::Cpu)),
        )
        .unwrap_err();
        assert!(
            format!("{error:#}").contains("needs 2 observation steps"),
            "{error:#}"
        );
    }

    #[test]
    fn a_server_that_does_not_answer_misses_the_deadline() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap().to_string();
        let config = tiny_policy().config;
        std::thread::spawn(move || {
            // Greets, then never answers: a server stuck in a long inference, or gone.
            let (mut stream, _) = listener.accept().unwrap();
            let hello = Hello {
                policy: config,
                checkpoint: "stuck".into(),
                precision: Precision::F32,
            };
            write_frame(&mut stream, &serde_json::to_vec(&hello).unwrap()).unwrap();
            std::thread::sleep(Duration::from_secs(30));
        });
        let remote = RemotePolicy::connect(&address, Duration::from_millis(300)).unwrap();
        let window = tiny_window(remote.config());
        let shape = [
            1,
            remote.config().horizon as i64,
            remote.config().action_dim as i64,
        ];
        let noise = Tensor::zeros(shape, (tch::Kind::Float, tch::Device::Cpu));
        let error = ChunkPolicy::act_from_noise(&remote, &window, noise).unwrap_err();
        let text = format!("{error:#}");
        assert!(
            text.contains("no answer within the deadline") && text.contains("300 ms"),
            "{text}"
        );
    }
}
