//! The endpoint the Quest2ROS app connects to, as if it were the ROS-TCP-Endpoint. It runs a
//! small tokio runtime on its own thread; the control loop reads the newest headset state from a
//! [`LatestSlot`] and never waits on the network.
//!
//! Per connection: handshake first, then frames. Keepalives are ignored, system commands
//! recorded or answered, data topics decoded into the headset state. A bad message drops the
//! frame; a broken frame closes the connection; both are logged with the reason. One client
//! drives at a time: a new connection from the driving client's address replaces the old one
//! (the app reconnecting), one from elsewhere is refused while the driver is live.

use std::collections::HashSet;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, broadcast, oneshot};

use super::connection::{Connection, ConnectionError};
use super::frame::Frame;
use super::protocol::{
    Hand, SystemCommand, TopicKind, handshake_frame, log_frame, parse_topic, topic_list_frame,
    topic_name,
};
use super::ros1::{Ovr2RosHapticFeedback, Ovr2RosInputs, PoseStamped, Ros1Message, Twist};
use crate::slot::LatestSlot;
use rig::PerArm;

/// The app's default endpoint port.
pub const DEFAULT_PORT: u16 = 10000;

/// How the endpoint listens and whom it accepts.
#[derive(Debug, Clone, PartialEq)]
pub struct EndpointConfig {
    /// Where to listen; `0.0.0.0:10000` by default.
    pub listen: SocketAddr,
    /// When set, only these client addresses may connect.
    pub allow: Option<Vec<IpAddr>>,
    /// A connection silent this long (no frame, not even a keepalive) is closed. The app sends a
    /// keepalive after about 1 s idle.
    pub idle_timeout: Duration,
}

impl Default for EndpointConfig {
    fn default() -> Self {
        EndpointConfig {
            listen: SocketAddr::new(IpAddr::V4(Ipv4Addr::UNSPECIFIED), DEFAULT_PORT),
            allow: None,
            idle_timeout: Duration::from_secs(5),
        }
    }
}

/// The newest pose of one controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerPose {
    /// Position in the app's frame (Unity: metres, Y up, left-handed).
    pub position: [f64; 3],
    /// Orientation quaternion x, y, z, w in the app's frame, unit norm.
    pub orientation: [f64; 4],
    /// When the frame carrying it was taken off the socket.
    pub received: Instant,
}

/// What one controller last reported.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HandState {
    pub pose: Option<ControllerPose>,
    pub twist: Twist,
    pub inputs: Ovr2RosInputs,
}

/// What the headset last reported, both hands. Reset to released, pose-less hands whenever the
/// driving client goes away, so a clutch can never stay engaged on a dead connection.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HeadsetState {
    pub hands: PerArm<HandState>,
    /// The driving client, if one is connected.
    pub client: Option<SocketAddr>,
}

/// A vibration of one controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HapticPulse {
    pub hand: Hand,
    /// 0..1.
    pub frequency: f32,
    /// 0..1.
    pub amplitude: f32,
    /// After this the server sends amplitude 0.
    pub duration: Duration,
}

/// Connection state for the GUI and logs.
#[derive(Debug, Clone, PartialEq)]
pub struct EndpointStatus {
    /// The bound address.
    pub listen: SocketAddr,
    /// Addresses to type into the app (LAN addresses first).
    pub app_addresses: Vec<SocketAddr>,
    /// The driving client, if connected.
    pub client: Option<SocketAddr>,
    pub connected_since: Option<Instant>,
    pub last_frame_at: Option<Instant>,
    pub last_pose_at: Option<Instant>,
    /// Frames received and dropped (bad message, unknown topic) over the endpoint's life.
    pub frames_received: u64,
    pub frames_dropped: u64,
    /// Connections accepted over the endpoint's life.
    pub connections: u64,
    /// Whether the driving client subscribed to each hand's haptic feedback topic.
    pub haptics_subscribed: PerArm<bool>,
    /// The latest notable event (connect, disconnect and why, a dropped frame and why).
    pub last_event: Option<String>,
}

impl EndpointStatus {
    /// How old the newest pose is, if there is one.
    pub fn last_pose_age(&self) -> Option<Duration> {
        self.last_pose_at.map(|t| t.elapsed())
    }

    /// Whether a client is connected.
    pub fn is_connected(&self) -> bool {
        self.client.is_some()
    }
}

/// A running endpoint. Dropping it stops the server and closes its connections.
pub struct QuestEndpoint {
    shared: Arc<Shared>,
    shutdown: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl QuestEndpoint {
    /// Binds the listen address and starts serving on a thread of its own. Bind errors (port in
    /// use, address not on this machine) come back here, naming the address.
    pub fn start(config: EndpointConfig) -> std::io::Result<QuestEndpoint> {
        let listener = std::net::TcpListener::bind(config.listen).map_err(|e| {
            std::io::Error::new(e.kind(), format!("cannot listen on {}: {e}", config.listen))
        })?;
        listener.set_nonblocking(true)?;
        let listen = listener.local_addr()?;
        let (haptics, _) = broadcast::channel(16);
        let shared = Arc::new(Shared {
            headset: Arc::new(LatestSlot::new(HeadsetState::default())),
            status: Mutex::new(EndpointStatus {
                listen,
                app_addresses: app_addresses(listen),
                client: None,
                connected_since: None,
                last_frame_at: None,
                last_pose_at: None,
                frames_received: 0,
                frames_dropped: 0,
                connections: 0,
                haptics_subscribed: PerArm::default(),
                last_event: None,
            }),
            driver: Mutex::new(None),
            haptics,
            config,
        });
        let (shutdown, stopped) = oneshot::channel();
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let serving = shared.clone();
        let thread = std::thread::Builder::new()
            .name("quest-endpoint".into())
            .spawn(move || {
                runtime.block_on(async move {
                    let listener = match TcpListener::from_std(listener) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::error!("quest endpoint: cannot use listener: {e}");
                            return;
                        }
                    };
                    tokio::select! {
                        () = accept_loop(listener, serving) => {}
                        _ = stopped => {}
                    }
                });
            })?;
        Ok(QuestEndpoint {
            shared,
            shutdown: Some(shutdown),
            thread: Some(thread),
        })
    }

    /// The bound address (useful when listening on port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.status().listen
    }

    /// The addresses to type into the app, LAN addresses first.
    pub fn app_addresses(&self) -> Vec<SocketAddr> {
        self.status().app_addresses
    }

    /// The newest headset state, shared with the control loop.
    pub fn headset(&self) -> Arc<LatestSlot<HeadsetState>> {
        self.shared.headset.clone()
    }

    /// A snapshot of the connection state.
    pub fn status(&self) -> EndpointStatus {
        self.shared.status().clone()
    }

    /// Asks the driving client's controller to vibrate. Returns false when no client is
    /// connected to receive it.
    pub fn haptic_pulse(&self, pulse: HapticPulse) -> bool {
        self.haptics().pulse(pulse)
    }

    /// A handle that sends haptic pulses from another thread.
    pub fn haptics(&self) -> HapticSender {
        HapticSender(self.shared.haptics.clone())
    }
}

/// Sends haptic pulses to whichever client drives.
#[derive(Debug, Clone)]
pub struct HapticSender(broadcast::Sender<HapticPulse>);

impl HapticSender {
    /// Queues a pulse; false when no client is connected.
    pub fn pulse(&self, pulse: HapticPulse) -> bool {
        self.0.send(pulse).is_ok()
    }
}

impl Drop for QuestEndpoint {
    fn drop(&mut self) {
        if let Some(shutdown) = self.shutdown.take() {
            let _ = shutdown.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// A one-line description of where the endpoint listens, for the terminal and the GUI.
pub fn describe_addresses(status: &EndpointStatus) -> String {
    let shown: Vec<String> = status
        .app_addresses
        .iter()
        .map(|a| a.ip().to_string())
        .collect();
    format!(
        "Quest2ROS endpoint listening on {}; in the app enter IP {} and port {}",
        status.listen,
        shown.join(" or "),
        status.listen.port()
    )
}

/// The addresses a client can reach `listen` at: the address itself when it is specific,
/// otherwise every interface address of the machine, non-loopback IPv4 first.
pub fn app_addresses(listen: SocketAddr) -> Vec<SocketAddr> {
    if !listen.ip().is_unspecified() {
        return vec![listen];
    }
    let mut ips: Vec<IpAddr> = if_addrs::get_if_addrs()
        .map(|interfaces| interfaces.into_iter().map(|i| i.ip()).collect())
        .unwrap_or_default();
    ips.retain(|ip| ip.is_ipv4() == listen.is_ipv4() || listen.is_ipv6());
    ips.sort_by_key(|ip| (ip.is_loopback(), ip.is_ipv6(), *ip));
    ips.dedup();
    if ips.is_empty() {
        ips.push(IpAddr::V4(Ipv4Addr::LOCALHOST));
    }
    ips.into_iter()
        .map(|ip| SocketAddr::new(ip, listen.port()))
        .collect()
}

struct Shared {
    headset: Arc<LatestSlot<HeadsetState>>,
    status: Mutex<EndpointStatus>,
    /// The driving connection: its id, address and a way to tell it to close.
    driver: Mutex<Option<Driver>>,
    haptics: broadcast::Sender<HapticPulse>,
    config: EndpointConfig,
}

struct Driver {
    id: u64,
    peer: SocketAddr,
    replaced: Arc<Notify>,
}

impl Shared {
    fn status(&self) -> std::sync::MutexGuard<'_, EndpointStatus> {
        self.status.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn event(&self, text: String) {
        self.status().last_event = Some(text);
    }

    /// Makes `peer` the driver if allowed; returns the notify that tells it it was replaced.
    fn claim(&self, id: u64, peer: SocketAddr) -> Result<Arc<Notify>, String> {
        if let Some(allow) = &self.config.allow
            && !allow.contains(&peer.ip())
        {
            return Err(format!("{peer} is not on the allow-list"));
        }
        let mut driver = self.driver.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(current) = driver.as_ref() {
            if current.peer.ip() != peer.ip() {
                return Err(format!("{} is driving; one client at a time", current.peer));
            }
            // The same headset reconnecting: its old connection is dead or dying.
            current.replaced.notify_one();
        }
        let replaced = Arc::new(Notify::new());
        *driver = Some(Driver {
            id,
            peer,
            replaced: replaced.clone(),
        });
        Ok(replaced)
    }

    /// Releases the driver seat if `id` still holds it, resetting the headset state.
    fn release(&self, id: u64) {
        let mut driver = self.driver.lock().unwrap_or_else(|e| e.into_inner());
        if driver.as_ref().is_some_and(|d| d.id == id) {
            *driver = None;
            drop(driver);
            self.headset.update(|h| *h = HeadsetState::default());
            let mut status = self.status();
            status.client = None;
            status.connected_since = None;
            status.haptics_subscribed = PerArm::default();
        }
    }
}

async fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    let mut next_id = 0u64;
    loop {
        let (socket, peer) = match listener.accept().await {
            Ok(accepted) => accepted,
            Err(e) => {
                // Out of descriptors and the like: wait instead of spinning.
                tracing::warn!("quest endpoint: accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        next_id += 1;
        let id = next_id;
        let shared = shared.clone();
        tokio::spawn(async move {
            let reason = serve(id, socket, peer, &shared).await;
            shared.release(id);
            let text = format!("{peer} disconnected: {reason}");
            tracing::info!("quest endpoint: {text}");
            shared.event(text);
        });
    }
}

/// Serves one connection to its end; returns why it ended.
async fn serve(id: u64, socket: TcpStream, peer: SocketAddr, shared: &Shared) -> String {
    if let Err(e) = socket.set_nodelay(true) {
        return format!("cannot set TCP_NODELAY: {e}");
    }
    let mut connection = Connection::new(socket);
    let replaced = match shared.claim(id, peer) {
        Ok(replaced) => replaced,
        Err(why) => {
            let _ = connection
                .write_frames(&[handshake_frame(), log_frame("error", &why)])
                .await;
            return format!("refused: {why}");
        }
    };
    {
        let mut status = shared.status();
        status.client = Some(peer);
        status.connected_since = Some(Instant::now());
        status.connections += 1;
        status.last_event = Some(format!("{peer} connected"));
    }
    let mut session = Session {
        state: HeadsetState {
            client: Some(peer),
            ..HeadsetState::default()
        },
        ..Session::default()
    };
    shared.headset.update(|h| *h = session.state);
    tracing::info!("quest endpoint: {peer} connected");
    if let Err(e) = connection.write_frame(&handshake_frame()).await {
        return format!("handshake not sent: {e}");
    }
    let mut haptics = shared.haptics.subscribe();
    let mut haptic_stops: PerArm<Option<tokio::time::Instant>> = PerArm::default();
    loop {
        let next_stop = [haptic_stops.left, haptic_stops.right]
            .into_iter()
            .flatten()
            .min();
        tokio::select! {
            read = tokio::time::timeout(shared.config.idle_timeout, connection.read_frame()) => {
                let frame = match read {
                    Err(_) => return format!("silent for {:?}", shared.config.idle_timeout),
                    Ok(Err(ConnectionError::Io(e))) => return format!("I/O error: {e}"),
                    Ok(Err(ConnectionError::Frame(e))) => return format!("bad frame: {e}"),
                    Ok(Ok(None)) => return "closed by the client".into(),
                    Ok(Ok(Some(frame))) => frame,
                };
                match session.handle(&frame, shared) {
                    Ok(Some(reply)) => {
                        if let Err(e) = connection.write_frame(&reply).await {
                            return format!("reply not sent: {e}");
                        }
                    }
                    Ok(None) => {}
                    Err(why) => session.dropped(why, peer, shared),
                }
                // Publish once the frames that arrived together are handled, so the control
                // loop wakes once per burst and sees its newest pose.
                if session.dirty && !connection.has_buffered_frame() {
                    session.dirty = false;
                    shared.headset.update(|h| *h = session.state);
                }
            }
            pulse = haptics.recv() => {
                let pulse = match pulse {
                    Ok(pulse) => pulse,
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return "endpoint stopped".into(),
                };
                if !session.subscribed.contains(&pulse.hand) {
                    tracing::debug!("quest endpoint: {peer} did not subscribe to {} haptics", pulse.hand);
                    continue;
                }
                let feedback = Ovr2RosHapticFeedback { frequency: pulse.frequency, amplitude: pulse.amplitude };
                let frame = Frame::new(topic_name(pulse.hand, TopicKind::HapticFeedback), feedback.to_bytes());
                if let Err(e) = connection.write_frame(&frame).await {
                    return format!("haptic feedback not sent: {e}");
                }
                *haptic_stops.get_mut(pulse.hand) = Some(tokio::time::Instant::now() + pulse.duration);
            }
            () = sleep_until_some(next_stop) => {
                let now = tokio::time::Instant::now();
                for hand in Hand::BOTH {
                    if haptic_stops.get(hand).is_some_and(|t| t <= now) {
                        *haptic_stops.get_mut(hand) = None;
                        let stop = Ovr2RosHapticFeedback { frequency: 0.0, amplitude: 0.0 };
                        let frame = Frame::new(topic_name(hand, TopicKind::HapticFeedback), stop.to_bytes());
                        if let Err(e) = connection.write_frame(&frame).await {
                            return format!("haptic stop not sent: {e}");
                        }
                    }
                }
            }
            () = replaced.notified() => return "replaced by a new connection from the same client".into(),
        }
    }
}

async fn sleep_until_some(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}

/// Per-connection protocol state.
#[derive(Default)]
struct Session {
    /// The headset state as this connection has seen it, published in bursts.
    state: HeadsetState,
    dirty: bool,
    published: Vec<(String, String)>,
    subscribed: HashSet<Hand>,
    drops: u64,
}

impl Session {
    /// Acts on one frame; returns a reply to send, or why the frame was dropped.
    fn handle(&mut self, frame: &Frame, shared: &Shared) -> Result<Option<Frame>, String> {
        let now = Instant::now();
        {
            let mut status = shared.status();
            status.frames_received += 1;
            status.last_frame_at = Some(now);
        }
        if frame.is_keepalive() {
            return Ok(None);
        }
        if frame.is_system_command() {
            return self.system_command(frame, shared);
        }
        let (hand, kind) = parse_topic(&frame.destination)
            .ok_or_else(|| format!("unknown topic {:?}", frame.destination))?;
        let error = |e: super::ros1::DecodeError| format!("{}: {e}", frame.destination);
        match kind {
            TopicKind::Pose => {
                let pose = PoseStamped::decode(&frame.payload).map_err(error)?;
                self.state.hands.get_mut(hand).pose = Some(ControllerPose {
                    position: pose.position,
                    orientation: pose.orientation,
                    received: now,
                });
                shared.status().last_pose_at = Some(now);
            }
            TopicKind::Twist => {
                self.state.hands.get_mut(hand).twist =
                    Twist::decode(&frame.payload).map_err(error)?;
            }
            TopicKind::Inputs => {
                self.state.hands.get_mut(hand).inputs =
                    Ovr2RosInputs::decode(&frame.payload).map_err(error)?;
            }
            TopicKind::HapticFeedback => {
                return Err(format!(
                    "{} is a server-to-headset topic",
                    frame.destination
                ));
            }
        }
        self.dirty = true;
        Ok(None)
    }

    fn system_command(&mut self, frame: &Frame, shared: &Shared) -> Result<Option<Frame>, String> {
        let command = SystemCommand::parse(frame).map_err(|e| e.to_string())?;
        match command {
            SystemCommand::Publish {
                topic,
                message_name,
            } => {
                if !self.published.iter().any(|(t, _)| *t == topic) {
                    self.published.push((topic, message_name));
                }
            }
            SystemCommand::Subscribe { topic, .. } => {
                if let Some((hand, TopicKind::HapticFeedback)) = parse_topic(&topic) {
                    self.subscribed.insert(hand);
                    *shared.status().haptics_subscribed.get_mut(hand) = true;
                } else {
                    tracing::info!(
                        "quest endpoint: subscription to {topic:?}, which this server never publishes"
                    );
                }
            }
            SystemCommand::TopicList => {
                let mut topics = self.published.clone();
                for hand in Hand::BOTH {
                    let kind = TopicKind::HapticFeedback;
                    topics.push((topic_name(hand, kind), kind.message_type().to_owned()));
                }
                return Ok(Some(topic_list_frame(&topics)));
            }
            SystemCommand::RemovePublisher { topic } => {
                self.published.retain(|(t, _)| *t != topic);
            }
            SystemCommand::RemoveSubscriber { topic } => {
                if let Some((hand, TopicKind::HapticFeedback)) = parse_topic(&topic) {
                    self.subscribed.remove(&hand);
                    *shared.status().haptics_subscribed.get_mut(hand) = false;
                }
            }
            SystemCommand::Ignored { name } => {
                tracing::info!("quest endpoint: ignoring system command {name}");
            }
        }
        Ok(None)
    }

    /// Counts and logs a dropped frame; the log is thinned so a flood cannot flood it too.
    fn dropped(&mut self, why: String, peer: SocketAddr, shared: &Shared) {
        self.drops += 1;
        if self.drops <= 5 || self.drops.is_multiple_of(10_000) {
            tracing::warn!(
                "quest endpoint: dropped a frame from {peer} ({} so far): {why}",
                self.drops
            );
        }
        let mut status = shared.status();
        status.frames_dropped += 1;
        status.last_event = Some(format!("dropped a frame from {peer}: {why}"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quest::headset::{HeadsetOptions, HeadsetScript, StandInHeadset};

    fn loopback() -> EndpointConfig {
        EndpointConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            ..EndpointConfig::default()
        }
    }

    fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !done() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    const BOTH_HANDS: &str = r#"
rate_hz = 200.0
repeat = true
[[key]]
t = 0.0
hand = "left"
position = [-0.2, 1.0, 0.3]
grip = 1.0
[[key]]
t = 0.0
hand = "right"
position = [0.2, 1.0, 0.3]
trigger = 0.5
[[key]]
t = 1.0
hand = "right"
position = [0.3, 1.0, 0.3]
trigger = 0.5
"#;

    #[test]
    fn a_headset_drives_both_hands_and_receives_haptics_on_its_feedback_topics() {
        let endpoint = QuestEndpoint::start(loopback()).unwrap();
        let script = HeadsetScript::parse(BOTH_HANDS, "test").unwrap();
        let headset = StandInHeadset::spawn(
            HeadsetOptions::new(endpoint.local_addr().to_string()),
            script,
        )
        .unwrap();
        let slot = endpoint.headset();
        wait_until("both hands", || {
            let (h, _) = slot.get();
            h.hands.left.pose.is_some() && h.hands.right.pose.is_some()
        });
        let (state, _) = slot.get();
        assert_eq!(state.hands.left.inputs.press_middle, 1.0);
        assert_eq!(state.hands.right.inputs.press_index, 0.5);
        assert!((state.hands.left.pose.unwrap().position[0] + 0.2).abs() < 1e-12);
        wait_until("haptic subscription", || {
            endpoint.status().haptics_subscribed.right
        });
        assert!(endpoint.haptic_pulse(HapticPulse {
            hand: Hand::Right,
            frequency: 0.5,
            amplitude: 0.8,
            duration: Duration::from_millis(20),
        }));
        std::thread::sleep(Duration::from_millis(100));
        let report = headset.stop();
        assert_eq!(report.haptic_frames, 2, "pulse and stop: {report:?}");
        assert_eq!(report.max_haptic_amplitude, 0.8);
        wait_until("disconnect", || !endpoint.status().is_connected());
        let (after, _) = slot.get();
        assert_eq!(after, HeadsetState::default(), "released on disconnect");
        let status = endpoint.status();
        assert_eq!(status.frames_dropped, 0, "{:?}", status.last_event);
        assert!(status.last_pose_age().is_some());
    }

    #[test]
    fn the_app_reconnecting_replaces_its_old_connection() {
        let endpoint = QuestEndpoint::start(loopback()).unwrap();
        let addr = endpoint.local_addr();
        let script = HeadsetScript::parse(BOTH_HANDS, "test").unwrap();
        let first =
            StandInHeadset::spawn(HeadsetOptions::new(addr.to_string()), script.clone()).unwrap();
        wait_until("first", || endpoint.status().connections == 1);
        // A second connection from the same address (127.0.0.1) is the app reconnecting.
        let second = StandInHeadset::spawn(HeadsetOptions::new(addr.to_string()), script).unwrap();
        wait_until("second", || endpoint.status().connections == 2);
        wait_until("poses after reconnect", || {
            endpoint.headset().get().0.hands.right.pose.is_some()
        });
        let report = second.stop();
        assert_eq!(report.connections, 1);
        let first = first.stop();
        assert!(
            first.disconnects.iter().any(|d| d.contains("closed")),
            "old connection closed by the server: {first:?}"
        );
    }

    #[test]
    fn clients_outside_the_allow_list_are_refused() {
        let endpoint = QuestEndpoint::start(EndpointConfig {
            allow: Some(vec!["192.0.2.1".parse().unwrap()]),
            ..loopback()
        })
        .unwrap();
        let mut stream = std::net::TcpStream::connect(endpoint.local_addr()).unwrap();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut stream, &mut bytes).unwrap();
        let mut buffer = bytes::BytesMut::from(&bytes[..]);
        assert_eq!(
            Frame::parse(&mut buffer).unwrap().unwrap().destination,
            "__handshake"
        );
        let error = Frame::parse(&mut buffer).unwrap().unwrap();
        assert_eq!(error.destination, "__error");
        assert!(String::from_utf8_lossy(&error.payload).contains("allow-list"));
        wait_until("refusal logged", || {
            endpoint
                .status()
                .last_event
                .is_some_and(|e| e.contains("refused"))
        });
        assert!(!endpoint.status().is_connected());
    }

    #[test]
    fn a_specific_listen_address_is_advertised_as_is_and_a_wildcard_lists_interfaces() {
        let specific: SocketAddr = "127.0.0.1:10000".parse().unwrap();
        assert_eq!(app_addresses(specific), vec![specific]);
        let all = app_addresses("0.0.0.0:10000".parse().unwrap());
        assert!(!all.is_empty() && all.iter().all(|a| a.port() == 10000 && a.is_ipv4()));
        // Loopback is listed last, so a LAN address comes first where there is one.
        let loopback_at = all.iter().position(|a| a.ip().is_loopback());
        assert!(loopback_at.is_none_or(|i| i == all.len() - 1 || all[i..].iter().all(|a| a.ip().is_loopback())));
    }
}
