//! Which V4L2 node is which camera. A rig file names a camera by its node (`/dev/video4`, or a
//! stable `/dev/v4l/by-id/...` link), by its name (`name:RealSense`), or by its USB serial
//! (`serial:XYZ`), which survives replugging and reordering of nodes.
//!
//! # Choosing a node
//! One USB camera exposes several nodes: a D435 has depth (Z16), infrared (GREY, Y8I, Y12I),
//! colour (YUYV) and, for each, a metadata node. [`enumerate`] lists every node that captures
//! video and streams (metadata nodes do not); [`select`] considers only those offering YUYV or
//! MJPEG, the formats crease converts, which leaves a D435's colour node alone.

use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::v4l2::{Device, FourCc, V4l2Error};

/// How a rig file names a camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSpec {
    /// A node's path (a `/dev/v4l/by-*` link is resolved by [`find`]).
    Path(PathBuf),
    /// A part of the camera's name: the V4L2 card name or the USB product name.
    Name(String),
    /// The USB serial number, exactly.
    Serial(String),
}

/// One capture node as [`enumerate`] found it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    pub path: PathBuf,
    /// The V4L2 card name, truncated by the kernel to 31 bytes.
    pub card: String,
    pub bus_info: String,
    /// The USB device's serial number, when it is a USB device that has one.
    pub serial: Option<String>,
    /// The USB device's product name, in full (`Intel(R) RealSense(TM) Depth Camera 435`).
    pub product: Option<String>,
    pub capture_formats: Vec<FourCc>,
}

/// Why no camera could be chosen; the errors list what there is to choose from.
#[derive(Debug, thiserror::Error)]
pub enum SelectError {
    #[error("`{spec}` is not a camera: {why} (expected /dev/videoN, name:TEXT or serial:TEXT)")]
    BadSpec { spec: String, why: String },
    #[error("no camera matches {spec}; cameras found: {available}")]
    NoMatch { spec: DeviceSpec, available: String },
    #[error("{spec} matches several cameras, name one of them: {matches}")]
    Ambiguous { spec: DeviceSpec, matches: String },
    #[error("cannot list {}: {source}", dir.display())]
    Scan {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Device(#[from] V4l2Error),
}

impl FromStr for DeviceSpec {
    type Err = SelectError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let bad = |why: &str| SelectError::BadSpec {
            spec: spec.to_string(),
            why: why.to_string(),
        };
        let parsed = if let Some(name) = spec.strip_prefix("name:") {
            DeviceSpec::Name(name.to_string())
        } else if let Some(serial) = spec.strip_prefix("serial:") {
            DeviceSpec::Serial(serial.to_string())
        } else if spec.starts_with('/') {
            DeviceSpec::Path(PathBuf::from(spec))
        } else {
            return Err(bad("neither an absolute path nor name:/serial:"));
        };
        match &parsed {
            DeviceSpec::Name(text) | DeviceSpec::Serial(text) if text.is_empty() => {
                Err(bad("nothing after the colon"))
            }
            _ => Ok(parsed),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Path(path) => write!(f, "{}", path.display()),
            DeviceSpec::Name(name) => write!(f, "name:{name}"),
            DeviceSpec::Serial(serial) => write!(f, "serial:{serial}"),
        }
    }
}

impl fmt::Display for DeviceInfo {
    /// `/dev/video4 (Intel(R) RealSense(TM) Depth Ca, serial 123, YUYV)`, for error messages.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({}", self.path.display(), self.card)?;
        if let Some(serial) = &self.serial {
            write!(f, ", serial {serial}")?;
        }
        let formats: Vec<String> = self.capture_formats.iter().map(|f| f.to_string()).collect();
        write!(f, ", {})", formats.join("/"))
    }
}

impl DeviceInfo {
    /// Whether crease can convert what the node delivers.
    pub fn offers_colour(&self) -> bool {
        self.capture_formats
            .iter()
            .any(|&f| f == FourCc::YUYV || f == FourCc::MJPEG)
    }

    fn matches(&self, spec: &DeviceSpec) -> bool {
        match spec {
            DeviceSpec::Path(path) => &self.path == path,
            DeviceSpec::Name(part) => {
                let part = part.to_lowercase();
                let names = [Some(&self.card), self.product.as_ref()];
                names
                    .into_iter()
                    .flatten()
                    .any(|name| name.to_lowercase().contains(&part))
            }
            DeviceSpec::Serial(serial) => self.serial.as_ref() == Some(serial),
        }
    }
}

/// The camera `spec` names among `devices`: the one colour node that matches. Pure, so rig
/// files can be checked against a recorded device list.
pub fn select<'a>(
    spec: &DeviceSpec,
    devices: &'a [DeviceInfo],
) -> Result<&'a DeviceInfo, SelectError> {
    let colour: Vec<&DeviceInfo> = devices.iter().filter(|d| d.offers_colour()).collect();
    let matching: Vec<&DeviceInfo> = colour.iter().copied().filter(|d| d.matches(spec)).collect();
    match matching[..] {
        [one] => Ok(one),
        [] => Err(SelectError::NoMatch {
            spec: spec.clone(),
            available: list(&colour),
        }),
        _ => Err(SelectError::Ambiguous {
            spec: spec.clone(),
            matches: list(&matching),
        }),
    }
}

fn list(devices: &[&DeviceInfo]) -> String {
    if devices.is_empty() {
        return "none".to_string();
    }
    let names: Vec<String> = devices.iter().map(|d| d.to_string()).collect();
    names.join("; ")
}

/// Every capture node under /dev, in node order, with its formats and USB identity. Nodes that
/// are not video capture (metadata, output) are left out; one that cannot be opened or asked
/// is an error naming it (often a missing `video` group membership), not silently skipped.
pub fn enumerate() -> Result<Vec<DeviceInfo>, SelectError> {
    enumerate_in(Path::new("/dev"), Path::new("/sys"))
}

/// [`enumerate`], then [`select`], with a path spec's symlinks resolved first.
pub fn find(spec: &DeviceSpec) -> Result<DeviceInfo, SelectError> {
    let devices = enumerate()?;
    let resolved = match spec {
        DeviceSpec::Path(path) => DeviceSpec::Path(fs::canonicalize(path).map_err(|source| {
            SelectError::Device(V4l2Error::Open {
                path: path.clone(),
                source,
            })
        })?),
        other => other.clone(),
    };
    select(&resolved, &devices).cloned()
}

fn enumerate_in(dev: &Path, sysfs: &Path) -> Result<Vec<DeviceInfo>, SelectError> {
    let scan_error = |source| SelectError::Scan {
        dir: dev.to_path_buf(),
        source,
    };
    let mut nodes: Vec<(u32, String)> = Vec::new();
    for entry in fs::read_dir(dev).map_err(scan_error)? {
        let name = entry.map_err(scan_error)?.file_name();
        if let Some(number) = name.to_str().and_then(video_node_number) {
            nodes.push((number, name.to_string_lossy().into_owned()));
        }
    }
    nodes.sort();
    let mut devices = Vec::new();
    for (_, name) in nodes {
        if let Some(info) = describe(
            &dev.join(&name),
            &sysfs.join("class/video4linux").join(&name),
        )? {
            devices.push(info);
        }
    }
    Ok(devices)
}

/// `N` of a `videoN` node name.
fn video_node_number(name: &str) -> Option<u32> {
    let digits = name.strip_prefix("video")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// One node, or `None` if it is not a capture node or vanished meanwhile (unplugged).
fn describe(path: &Path, class_dir: &Path) -> Result<Option<DeviceInfo>, SelectError> {
    let device = match Device::open(path) {
        Ok(device) => device,
        Err(V4l2Error::NotCapture { .. }) => return Ok(None),
        Err(V4l2Error::Open { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            return Ok(None);
        }
        Err(other) => return Err(other.into()),
    };
    let usb = usb_device_dir(class_dir);
    let read = |file: &str| usb.as_ref().and_then(|dir| read_trimmed(&dir.join(file)));
    Ok(Some(DeviceInfo {
        path: path.to_path_buf(),
        card: device.capability().card.clone(),
        bus_info: device.capability().bus_info.clone(),
        serial: read("serial"),
        product: read("product"),
        capture_formats: device.formats()?,
    }))
}

/// The USB device a video node belongs to: `/sys/class/video4linux/videoN/device` is the USB
/// interface (`1-2:1.3`); the first directory above it with an `idVendor` is the device (`1-2`),
/// which holds `serial` and `product`. Stopping at the first keeps a hub's or the root hub's
/// serial (the host controller's PCI address) from being taken for the camera's.
fn usb_device_dir(class_dir: &Path) -> Option<PathBuf> {
    let interface = fs::canonicalize(class_dir.join("device")).ok()?;
    interface
        .ancestors()
        .find(|dir| dir.join("idVendor").is_file())
        .map(Path::to_path_buf)
}

fn read_trimmed(path: &Path) -> Option<String> {
    let text = fs::read_to_string(path).ok()?;
    let text = text.trim();
    (!text.is_empty()).then(|| text.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(n: u32, card: &str, serial: Option<&str>, formats: &[&[u8; 4]]) -> DeviceInfo {
        DeviceInfo {
            path: PathBuf::from(format!("/dev/video{n}")),
            card: card.to_string(),
            bus_info: "usb-0000:00:14.0-2".to_string(),
            serial: serial.map(str::to_string),
            product: None,
            capture_formats: formats.iter().map(|f| FourCc::new(f)).collect(),
        }
    }

    /// Two D435s (depth, infrared and colour nodes each; metadata nodes never get listed) and a
    /// UVC webcam.
    fn rig() -> Vec<DeviceInfo> {
        let d435 = "Intel(R) RealSense(TM) Depth Ca";
        let mut devices = Vec::new();
        for (base, serial) in [(0, "843112071234"), (6, "843112075678")] {
            devices.push(node(base, d435, Some(serial), &[b"Z16 "]));
            devices.push(node(
                base + 2,
                d435,
                Some(serial),
                &[b"GREY", b"Y8I ", b"Y12I"],
            ));
            let mut colour = node(base + 4, d435, Some(serial), &[b"YUYV"]);
            colour.product = Some("Intel(R) RealSense(TM) Depth Camera 435".to_string());
            devices.push(colour);
        }
        devices.push(node(12, "HD Pro Webcam C920", None, &[b"YUYV", b"MJPG"]));
        devices
    }

    fn spec(text: &str) -> DeviceSpec {
        text.parse().unwrap()
    }

    #[test]
    fn specs_parse_and_print_back() {
        for text in ["/dev/video4", "name:D435", "serial:843112071234"] {
            assert_eq!(spec(text).to_string(), text);
        }
        assert_eq!(spec("name:C920"), DeviceSpec::Name("C920".into()));
        for bad in ["video4", "name:", "serial:", "usb:1-2"] {
            let error = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(error.to_string().contains(&format!("`{bad}`")), "{error}");
        }
    }

    #[test]
    fn a_serial_picks_that_cameras_colour_node() {
        let devices = rig();
        let chosen = select(&spec("serial:843112075678"), &devices).unwrap();
        assert_eq!(chosen.path, PathBuf::from("/dev/video10"));
    }

    #[test]
    fn a_name_matches_the_full_product_name_and_ignores_case() {
        let devices = rig();
        // The card name is cut before "435", so only the USB product name can match it. (Neither
        // says "D435": `name:D435` finds no RealSense.)
        let error = select(&spec("name:depth camera 435"), &devices).unwrap_err();
        let text = error.to_string();
        assert!(matches!(error, SelectError::Ambiguous { .. }), "{text}");
        assert!(
            text.contains("/dev/video4") && text.contains("/dev/video10"),
            "{text}"
        );
        assert!(
            !text.contains("/dev/video0 "),
            "depth nodes are not candidates: {text}"
        );
        let webcam = select(&spec("name:c920"), &devices).unwrap();
        assert_eq!(webcam.path, PathBuf::from("/dev/video12"));
    }

    #[test]
    fn a_path_must_be_a_colour_node() {
        let devices = rig();
        assert_eq!(
            select(&spec("/dev/video4"), &devices).unwrap().card,
            devices[2].card
        );
        // The depth node exists but delivers Z16, which crease cannot show.
        let error = select(&spec("/dev/video0"), &devices).unwrap_err();
        let text = error.to_string();
        assert!(matches!(error, SelectError::NoMatch { .. }), "{text}");
        assert!(
            text.contains(
                "/dev/video4 (Intel(R) RealSense(TM) Depth Ca, serial 843112071234, YUYV)"
            ),
            "{text}"
        );
        assert!(
            text.contains("/dev/video12 (HD Pro Webcam C920, YUYV/MJPG)"),
            "{text}"
        );
    }

    #[test]
    fn no_match_among_no_cameras_says_so() {
        let error = select(&spec("serial:1"), &[]).unwrap_err();
        assert_eq!(
            error.to_string(),
            "no camera matches serial:1; cameras found: none"
        );
    }

    #[test]
    fn node_names_are_video_and_a_number() {
        assert_eq!(video_node_number("video12"), Some(12));
        for other in ["video", "video1a", "vbi0", "v4l-subdev0", "media0"] {
            assert_eq!(video_node_number(other), None, "{other}");
        }
    }

    #[test]
    fn the_serial_is_the_usb_devices_not_the_hubs() {
        let sys = tempfile::tempdir().unwrap();
        let root_hub = sys.path().join("devices/pci0000:00/0000:00:14.0/usb2");
        let camera = root_hub.join("2-1");
        let node = camera.join("2-1:1.3/video4linux/video4");
        fs::create_dir_all(&node).unwrap();
        for (dir, serial) in [(&root_hub, "0000:00:14.0"), (&camera, "843112071234\n")] {
            fs::write(dir.join("idVendor"), "8086\n").unwrap();
            fs::write(dir.join("serial"), serial).unwrap();
        }
        fs::write(
            camera.join("product"),
            "Intel(R) RealSense(TM) Depth Camera 435\n",
        )
        .unwrap();
        // As in sysfs: the class entry links to the node, whose `device` is the interface.
        std::os::unix::fs::symlink("../../../2-1:1.3", node.join("device")).unwrap();
        let class = sys.path().join("class/video4linux");
        fs::create_dir_all(&class).unwrap();
        std::os::unix::fs::symlink(&node, class.join("video4")).unwrap();

        let usb = usb_device_dir(&class.join("video4")).unwrap();
        assert_eq!(read_trimmed(&usb.join("serial")).unwrap(), "843112071234");
        assert_eq!(fs::canonicalize(camera).unwrap(), usb);
        assert_eq!(usb_device_dir(&class.join("video9")), None);
    }

    #[test]
    fn enumerating_a_dev_dir_without_video_nodes_finds_none() {
        let dev = tempfile::tempdir().unwrap();
        fs::write(dev.path().join("null"), "").unwrap();
        fs::write(dev.path().join("video-not-a-node"), "").unwrap();
        assert_eq!(enumerate_in(dev.path(), dev.path()).unwrap(), vec![]);
        let missing = enumerate_in(&dev.path().join("nope"), dev.path()).unwrap_err();
        assert!(missing.to_string().starts_with("cannot list"), "{missing}");
    }

    #[test]
    fn enumerating_refuses_a_video_node_it_cannot_ask() {
        // A plain file named like a node: opening works, VIDIOC_QUERYCAP does not.
        let dev = tempfile::tempdir().unwrap();
        fs::write(dev.path().join("video3"), "").unwrap();
        let error = enumerate_in(dev.path(), dev.path()).unwrap_err();
        let text = error.to_string();
        assert!(
            text.contains("video3") && text.contains("VIDIOC_QUERYCAP"),
            "{text}"
        );
    }
}
