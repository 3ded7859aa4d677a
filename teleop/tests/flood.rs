//! Throws well over 100,000 random and malformed frames at a running endpoint over loopback,
//! then checks that a well-behaved headset is still served and memory did not grow.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use teleop::quest::protocol::{Hand, TopicKind, topic_name};
use teleop::quest::ros1::{Header, Ovr2RosInputs, PoseStamped, Ros1Message};
use teleop::quest::{
    EndpointConfig, Frame, HeadsetOptions, HeadsetScript, QuestEndpoint, StandInHeadset,
};

/// Frames the endpoint drops but keeps the connection for.
fn droppable(rng: &mut impl Rng) -> Frame {
    let hand = if rng.random_bool(0.5) {
        Hand::Left
    } else {
        Hand::Right
    };
    match rng.random_range(0..9) {
        0 => {
            // A pose with NaN, infinity or a non-unit quaternion.
            let mut pose = PoseStamped {
                header: Header::default(),
                position: [0.1, 1.0, 0.2],
                orientation: [0.0, 0.0, 0.0, 1.0],
            };
            match rng.random_range(0..3) {
                0 => pose.position[rng.random_range(0..3)] = f64::NAN,
                1 => pose.orientation[rng.random_range(0..4)] = f64::INFINITY,
                _ => pose.orientation = [rng.random(), rng.random(), 2.0, rng.random()],
            }
            Frame::new(topic_name(hand, TopicKind::Pose), pose.to_bytes())
        }
        1 => {
            // A data topic with random bytes of a random (mostly wrong) length.
            let kinds = [TopicKind::Pose, TopicKind::Twist, TopicKind::Inputs];
            let kind = kinds[rng.random_range(0..3)];
            let len = rng.random_range(0..120);
            Frame::new(
                topic_name(hand, kind),
                (0..len).map(|_| rng.random()).collect(),
            )
        }
        2 => Frame::new("__publish", b"{\"topic\": ".to_vec()),
        3 => Frame::new("__subscribe", vec![0xc3, 0x28, b'{', b'}']),
        4 => Frame::new(
            format!("__made_up_{}", rng.random::<u16>()),
            b"{}\0".to_vec(),
        ),
        5 => Frame::new(
            format!("/not_a_topic_{}", rng.random::<u8>()),
            vec![1, 2, 3],
        ),
        6 => Frame::new(topic_name(hand, TopicKind::HapticFeedback), vec![0; 8]),
        7 => {
            let mut inputs = Ovr2RosInputs::default().to_bytes();
            inputs[0] = rng.random_range(2..=255);
            Frame::new(topic_name(hand, TopicKind::Inputs), inputs)
        }
        _ => Frame::new("__topic_list", b"not json\0\0".to_vec()),
    }
}

/// Bytes after which the endpoint must close the connection.
fn fatal(rng: &mut impl Rng) -> Vec<u8> {
    match rng.random_range(0..4) {
        0 => (rng.random_range(100_000u32..=u32::MAX))
            .to_le_bytes()
            .to_vec(),
        1 => {
            let mut b = 3u32.to_le_bytes().to_vec();
            b.extend_from_slice(b"abc");
            b.extend_from_slice(&(rng.random_range(70_000u32..=u32::MAX)).to_le_bytes());
            b
        }
        2 => vec![2, 0, 0, 0, 0xff, 0xfe, 0, 0, 0, 0],
        _ => {
            // Truncated: a frame cut short, then the connection closes.
            let frame = Frame::new("q2r_right_hand_pose", vec![0; 72]).to_bytes();
            frame[..rng.random_range(1..frame.len())].to_vec()
        }
    }
}

fn rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches(" kB").trim().parse().ok())
        .unwrap_or(0)
}

fn drain(stream: &mut TcpStream) {
    stream
        .set_read_timeout(Some(Duration::from_millis(1)))
        .unwrap();
    let mut sink = [0u8; 4096];
    while let Ok(n) = stream.read(&mut sink) {
        if n == 0 {
            break;
        }
    }
}

#[test]
fn the_endpoint_survives_a_flood_of_malformed_frames_and_still_serves_a_headset() {
    let endpoint = QuestEndpoint::start(EndpointConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        ..EndpointConfig::default()
    })
    .unwrap();
    let addr = endpoint.local_addr();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let rss_before = rss_kib();
    let started = Instant::now();
    let mut sent = 0u64;
    let mut fatal_sent = 0u64;
    while sent < 125_000 {
        let mut stream = TcpStream::connect(addr).unwrap();
        stream.set_nodelay(true).unwrap();
        // Bursts of droppable frames in one write, then sometimes a fatal ending.
        for _ in 0..20 {
            let mut burst = Vec::new();
            for _ in 0..250 {
                droppable(&mut rng).encode(&mut burst);
                sent += 1;
            }
            if stream.write_all(&burst).is_err() {
                break;
            }
        }
        drain(&mut stream);
        if rng.random_bool(0.7) {
            let _ = stream.write_all(&fatal(&mut rng));
            fatal_sent += 1;
            sent += 1;
        }
    }
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "flood took {:?}",
        started.elapsed()
    );
    // Let the server finish what is in flight, then count.
    let mut received = endpoint.status().frames_received;
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let now = endpoint.status().frames_received;
        if now == received {
            break;
        }
        received = now;
    }
    let flooded = endpoint.status();
    // Every frame taken off a socket counts; some random payloads happen to decode (a Twist is
    // any 48 finite bytes) and unknown system commands are ignored rather than dropped.
    assert!(
        flooded.frames_received >= 100_000,
        "received {}",
        flooded.frames_received
    );
    assert!(
        flooded.frames_dropped * 10 >= flooded.frames_received * 8,
        "dropped {} of {}",
        flooded.frames_dropped,
        flooded.frames_received
    );

    // A headset that speaks the protocol properly is served afterwards.
    let script = HeadsetScript::parse(
        "rate_hz = 100.0\n[[key]]\nt = 0.0\nhand = \"right\"\nposition = [0.1, 1.0, 0.2]\ngrip = 1.0\n[[key]]\nt = 0.5\nhand = \"right\"\nposition = [0.2, 1.0, 0.2]\ngrip = 1.0\n",
        "well-behaved",
    )
    .unwrap();
    let headset = StandInHeadset::spawn(HeadsetOptions::new(addr.to_string()), script).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    let slot = endpoint.headset();
    loop {
        let (state, _) = slot.get();
        if let Some(pose) = state.hands.right.pose
            && pose.position[0] > 0.1
            && state.hands.right.inputs.press_middle == 1.0
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the well-behaved headset was not served"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let report = headset.join();
    assert_eq!(report.connections, 1, "{report:?}");
    let status = endpoint.status();
    assert!(
        status.connections > fatal_sent,
        "{} connections",
        status.connections
    );
    let grown_mib = rss_kib().saturating_sub(rss_before) / 1024;
    assert!(grown_mib < 64, "memory grew by {grown_mib} MiB");
}
