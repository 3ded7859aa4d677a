//! Garments and folding preferences as data: the TOML files under `assets/garments/`, their
//! schema, and the validation that turns a file into a [`Garment`] or a clear [`SimError`].
//!
//! One file describes one garment: its outline (a simple polygon in metres, garment frame with x
//! to the garment's right and y towards its top), named landmarks, cloth parameters, the arms and
//! cameras its tasks use, and its three preferences `pref_1`, `pref_2`, `pref_3`. A preference is an
//! ordered list of steps; a step gives, for every arm the garment uses, a pick landmark and a
//! place target. Targets are expressed on the garment itself (a landmark, a point between two
//! landmarks, or a point of the garment), so they are well defined wherever the garment lies.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rig::ArmSide;
use serde::{Deserialize, Serialize};

use crate::geometry;

/// The names of the three preferences every garment has.
pub const PREFERENCE_NAMES: [&str; 3] = ["pref_1", "pref_2", "pref_3"];

/// The garments shipped with crease, compiled in so the binary works from any folder.
pub const BUILTIN_GARMENTS: [(&str, &str); 3] = [
    (
        "trousers",
        include_str!("../../assets/garments/trousers.toml"),
    ),
    (
        "sleeves",
        include_str!("../../assets/garments/sleeves.toml"),
    ),
    ("tshirt", include_str!("../../assets/garments/tshirt.toml")),
];

/// Why an asset file could not be used. Every message names the file, and where it applies the
/// garment, the preference and the field.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not a valid garment file: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: garment `{garment}`{}: {field}: {problem}", preference.as_ref().map(|p| format!(", preference `{p}`")).unwrap_or_default())]
    Invalid {
        file: PathBuf,
        garment: String,
        preference: Option<String>,
        field: String,
        problem: String,
    },
    #[error("no garment `{name}` (known: {known})")]
    UnknownGarment { name: String, known: String },
    #[error("garment `{garment}` has no preference `{name}` (known: pref_1, pref_2, pref_3)")]
    UnknownPreference { garment: String, name: String },
}

// ---------------------------------------------------------------------------------------------
// The file schema.

/// One garment file, exactly as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GarmentFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// The arms its tasks use: `["right"]` or `["left", "right"]`.
    pub arms: Vec<String>,
    /// The cameras its tasks observe: `birdseye`, `left_wrist`, `right_wrist`.
    pub cameras: Vec<String>,
    /// Outline polygon, metres, garment frame, either orientation.
    pub outline: Vec<[f64; 2]>,
    /// Named points of the garment, metres, garment frame.
    pub landmarks: BTreeMap<String, [f64; 2]>,
    pub cloth: ClothParams,
    #[serde(default)]
    pub pose: PoseParams,
    /// Longest an episode may run, simulated seconds.
    #[serde(default = "default_time_limit")]
    pub time_limit_s: f64,
    /// How close (metres, horizontally) a placed landmark must land to its target by default.
    #[serde(default = "default_tolerance")]
    pub place_tolerance: f64,
    pub preferences: BTreeMap<String, PreferenceFile>,
}

fn default_time_limit() -> f64 {
    60.0
}

fn default_tolerance() -> f64 {
    0.05
}

/// Physical parameters of a garment's cloth.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ClothParams {
    /// Particle grid spacing, metres.
    pub spacing: f64,
    /// Areal density, kg/m^2.
    pub mass_per_area: f64,
    /// XPBD compliance of the grid edges (m/N); 0 is inextensible.
    pub stretch_compliance: f64,
    /// XPBD compliance of the cell diagonals.
    pub shear_compliance: f64,
    /// XPBD compliance of the skip-one bending links; larger is floppier.
    pub bend_compliance: f64,
    /// Coulomb friction coefficient between cloth and table (0..1).
    pub friction: f64,
    /// Friction between cloth layers: fraction of relative sliding removed per contact (0..1).
    #[serde(default = "default_layer_friction")]
    pub layer_friction: f64,
    /// Collision thickness between cloth layers, metres.
    pub thickness: f64,
    /// Velocity damping per second.
    pub damping: f64,
}

fn default_layer_friction() -> f64 {
    0.3
}

/// How the initial pose is randomised from the seed.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoseParams {
    /// Nominal garment centre on the table, metres.
    #[serde(default)]
    pub centre: [f64; 2],
    /// Uniform jitter of the centre, metres, each axis.
    pub position_jitter: f64,
    /// Uniform jitter of the rotation about z, degrees.
    pub rotation_jitter_deg: f64,
    /// Height of the initial wrinkles, metres.
    pub wrinkle: f64,
}

impl Default for PoseParams {
    fn default() -> Self {
        PoseParams {
            centre: [0.0, 0.0],
            position_jitter: 0.03,
            rotation_jitter_deg: 8.0,
            wrinkle: 0.01,
        }
    }
}

/// One preference, exactly as written.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PreferenceFile {
    /// What a person would call it, e.g. "legs first, then in half".
    pub description: String,
    pub steps: Vec<StepFile>,
}

/// One step: the pick-and-place of each arm, executed together.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StepFile {
    #[serde(default)]
    pub left: Option<ActionFile>,
    #[serde(default)]
    pub right: Option<ActionFile>,
}

/// One arm's pick-and-place.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ActionFile {
    /// The landmark to pick (and lift).
    pub pick: String,
    /// Where to place it.
    pub place: TargetFile,
    /// Overrides the garment's place tolerance for this action, metres.
    #[serde(default)]
    pub tolerance: Option<f64>,
}

/// A place target, on the garment as it lies now.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TargetFile {
    /// Onto this landmark.
    #[serde(default)]
    pub on: Option<String>,
    /// Onto the point a fraction `at` of the way from the first landmark to the second.
    #[serde(default)]
    pub between: Option<[String; 2]>,
    #[serde(default)]
    pub at: Option<f64>,
    /// Onto this point of the garment (garment frame, metres), wherever it lies now.
    #[serde(default)]
    pub point: Option<[f64; 2]>,
}

// ---------------------------------------------------------------------------------------------
// The validated form.

/// A validated garment, ready to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct Garment {
    pub name: String,
    pub description: String,
    /// The arms its tasks use, left first.
    pub arms: Vec<ArmSide>,
    /// The cameras its tasks observe, in the order they are rendered.
    pub cameras: Vec<String>,
    /// Outline, counter-clockwise.
    pub outline: Vec<[f64; 2]>,
    /// Landmarks by name, in name order.
    pub landmarks: Vec<(String, [f64; 2])>,
    pub cloth: ClothParams,
    pub pose: PoseParams,
    pub time_limit_s: f64,
    pub place_tolerance: f64,
    /// `pref_1`, `pref_2`, `pref_3`, in this order.
    pub preferences: Vec<Preference>,
    /// Where it was read from (`builtin:NAME` for the compiled-in copies).
    pub source: PathBuf,
}

impl Garment {
    /// Whether both arms are used.
    pub fn is_bimanual(&self) -> bool {
        self.arms.len() == 2
    }

    /// The index of a landmark by name.
    pub fn landmark_index(&self, name: &str) -> Option<usize> {
        self.landmarks.iter().position(|(n, _)| n == name)
    }

    /// A preference by name (`pref_1` ...).
    pub fn preference(&self, name: &str) -> Result<&Preference, SimError> {
        self.preferences
            .iter()
            .find(|p| p.name == name)
            .ok_or_else(|| SimError::UnknownPreference {
                garment: self.name.clone(),
                name: name.to_string(),
            })
    }
}

/// A validated folding preference.
#[derive(Debug, Clone, PartialEq)]
pub struct Preference {
    /// `pref_1`, `pref_2` or `pref_3`.
    pub name: String,
    pub description: String,
    pub steps: Vec<Step>,
}

/// One synchronised step: an action for every arm the garment uses, left first.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub actions: Vec<Action>,
}

/// One arm's pick-and-place, with landmarks resolved to indices into [`Garment::landmarks`].
#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    pub arm: ArmSide,
    pub pick: usize,
    pub place: Target,
    pub tolerance: f64,
}

/// A place target, resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// The landmark with this index.
    On(usize),
    /// `(1 - t) a + t b` for landmarks `a`, `b`.
    Between(usize, usize, f64),
    /// A point of the garment, garment frame.
    Point([f64; 2]),
}

/// Where a fold made one preference's way parts from another's, for one arm: the arm's
/// gripper changes before it (each pick closes the gripper, each place opens it), so that a
/// recorded episode's commands give the time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Departure {
    pub arm: ArmSide,
    /// 2k when the arm's pick k differs (it departs as it lets go of place k - 1), 2k + 1 when
    /// only its place k does (it departs once it holds pick k).
    pub gripper_changes: usize,
}

impl Preference {
    /// Where folding this preference's way departs from `other`'s, for each arm whose sequence
    /// of picks and places differs (none when every arm's is the same).
    pub fn departures_from(&self, other: &Preference) -> Vec<Departure> {
        let of_arm = |pref: &Preference, arm: ArmSide| -> Vec<(usize, Target)> {
            (pref.steps.iter().flat_map(|s| &s.actions))
                .filter(|a| a.arm == arm)
                .map(|a| (a.pick, a.place))
                .collect()
        };
        ArmSide::BOTH
            .into_iter()
            .filter_map(|arm| {
                let (mine, theirs) = (of_arm(self, arm), of_arm(other, arm));
                let shared = mine.iter().zip(&theirs).take_while(|(a, b)| a == b).count();
                let gripper_changes = match (mine.get(shared), theirs.get(shared)) {
                    (None, None) => return None,
                    (Some(a), Some(b)) if a.0 == b.0 => 2 * shared + 1,
                    _ => 2 * shared,
                };
                Some(Departure {
                    arm,
                    gripper_changes,
                })
            })
            .collect()
    }
}

/// A garment and one of its preferences: one of the nine tasks.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub garment: Garment,
    /// Index into `garment.preferences`.
    pub preference: usize,
}

impl Task {
    /// The garment's name, e.g. `trousers`.
    pub fn garment_name(&self) -> &str {
        &self.garment.name
    }

    /// The preference's name, e.g. `pref_1`.
    pub fn preference_name(&self) -> &str {
        &self.pref().name
    }

    /// Whether both arms are used.
    pub fn is_bimanual(&self) -> bool {
        self.garment.is_bimanual()
    }

    /// The cameras the task observes, in render order.
    pub fn cameras(&self) -> &[String] {
        &self.garment.cameras
    }

    /// The task's preference.
    pub fn pref(&self) -> &Preference {
        &self.garment.preferences[self.preference]
    }

    /// `"<garment>/<pref>"`, e.g. `trousers/pref_1`.
    pub fn key(&self) -> rig::task::TaskKey {
        rig::task::TaskKey::new(&self.garment.name, &self.pref().name)
    }
}

/// All garments known to a run, and so all tasks.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskLibrary {
    pub garments: Vec<Garment>,
}

impl TaskLibrary {
    /// The garments compiled into the binary (copies of `assets/garments/`).
    pub fn builtin() -> Self {
        let garments = BUILTIN_GARMENTS
            .iter()
            .map(|(name, text)| {
                parse_garment(text, Path::new(&format!("builtin:{name}.toml")))
                    .unwrap_or_else(|e| panic!("built-in garment {name} is invalid: {e}"))
            })
            .collect();
        TaskLibrary { garments }
    }

    /// The garments of `dir` when one is given (a `--assets` flag), else the default ones
    /// ([`TaskLibrary::load_default`]).
    pub fn load(dir: Option<&Path>) -> Result<Self, SimError> {
        match dir {
            Some(dir) => Self::load_dir(dir),
            None => Self::load_default(),
        }
    }

    /// The garments of `$CREASE_ASSETS` when set, else of the first `assets/` found in the
    /// working folder or the source tree, else the built-in copies.
    pub fn load_default() -> Result<Self, SimError> {
        if let Some(dir) = std::env::var_os("CREASE_ASSETS") {
            return Self::load_dir(Path::new(&dir));
        }
        let source_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets");
        for dir in [PathBuf::from("assets"), source_tree] {
            if dir.join("garments").is_dir() {
                return Self::load_dir(&dir);
            }
        }
        Ok(Self::builtin())
    }

    /// Every `*.toml` in `dir/garments/` (or in `dir` itself when it has no `garments/`), sorted
    /// by file name.
    pub fn load_dir(dir: &Path) -> Result<Self, SimError> {
        let garments_dir = if dir.join("garments").is_dir() {
            dir.join("garments")
        } else {
            dir.to_path_buf()
        };
        let io = |source| SimError::Io {
            file: garments_dir.clone(),
            source,
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(&garments_dir)
            .map_err(io)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
            .collect();
        files.sort();
        let garments = files
            .iter()
            .map(|f| load_garment(f))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(TaskLibrary { garments })
    }

    /// A garment by name.
    pub fn garment(&self, name: &str) -> Result<&Garment, SimError> {
        self.garments
            .iter()
            .find(|g| g.name == name)
            .ok_or_else(|| SimError::UnknownGarment {
                name: name.to_string(),
                known: self
                    .garments
                    .iter()
                    .map(|g| g.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// The task `garment/pref`.
    pub fn task(&self, garment: &str, pref: &str) -> Result<Task, SimError> {
        let g = self.garment(garment)?;
        let preference = g
            .preferences
            .iter()
            .position(|p| p.name == pref)
            .ok_or_else(|| SimError::UnknownPreference {
                garment: g.name.clone(),
                name: pref.to_string(),
            })?;
        Ok(Task {
            garment: g.clone(),
            preference,
        })
    }

    /// Every task, garment by garment, pref_1 first.
    pub fn tasks(&self) -> Vec<Task> {
        self.garments
            .iter()
            .flat_map(|g| {
                (0..g.preferences.len()).map(move |preference| Task {
                    garment: g.clone(),
                    preference,
                })
            })
            .collect()
    }
}

/// Reads and validates one garment file.
pub fn load_garment(file: &Path) -> Result<Garment, SimError> {
    let text = std::fs::read_to_string(file).map_err(|source| SimError::Io {
        file: file.to_path_buf(),
        source,
    })?;
    parse_garment(&text, file)
}

/// Validates the text of a garment file; `file` is only used in messages.
pub fn parse_garment(text: &str, file: &Path) -> Result<Garment, SimError> {
    let raw: GarmentFile = toml::from_str(text).map_err(|e| SimError::Parse {
        file: file.to_path_buf(),
        message: e.to_string(),
    })?;
    validate(raw, file)
}

struct Checker<'a> {
    file: &'a Path,
    garment: String,
}

impl Checker<'_> {
    fn err(
        &self,
        preference: Option<&str>,
        field: impl Into<String>,
        problem: impl Into<String>,
    ) -> SimError {
        SimError::Invalid {
            file: self.file.to_path_buf(),
            garment: self.garment.clone(),
            preference: preference.map(str::to_string),
            field: field.into(),
            problem: problem.into(),
        }
    }
}

fn validate(raw: GarmentFile, file: &Path) -> Result<Garment, SimError> {
    let c = Checker {
        file,
        garment: raw.name.clone(),
    };
    if raw.name.trim().is_empty()
        || !raw
            .name
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
    {
        return Err(c.err(
            None,
            "name",
            "must be a non-empty word of letters, digits, '_' or '-'",
        ));
    }

    // Arms.
    let mut arms = Vec::new();
    for (i, a) in raw.arms.iter().enumerate() {
        let side = match a.as_str() {
            "left" => ArmSide::Left,
            "right" => ArmSide::Right,
            other => {
                return Err(c.err(
                    None,
                    format!("arms[{i}]"),
                    format!("unknown arm `{other}` (use `left` or `right`)"),
                ));
            }
        };
        if arms.contains(&side) {
            return Err(c.err(None, "arms", format!("arm `{a}` is listed twice")));
        }
        arms.push(side);
    }
    if arms.is_empty() {
        return Err(c.err(
            None,
            "arms",
            "lists no arm (use [\"right\"] or [\"left\", \"right\"])",
        ));
    }
    arms.sort_by_key(|a| a.index());

    // Cameras.
    if raw.cameras.is_empty() {
        return Err(c.err(None, "cameras", "lists no camera"));
    }
    for (i, cam) in raw.cameras.iter().enumerate() {
        let ok = match cam.as_str() {
            "birdseye" => true,
            "left_wrist" => arms.contains(&ArmSide::Left),
            "right_wrist" => arms.contains(&ArmSide::Right),
            _ => false,
        };
        if !ok {
            return Err(c.err(
                None,
                format!("cameras[{i}]"),
                format!("`{cam}` is not a camera of this garment's rig (birdseye, or the wrist camera of an arm it uses)"),
            ));
        }
        if raw.cameras[..i].contains(cam) {
            return Err(c.err(None, "cameras", format!("camera `{cam}` is listed twice")));
        }
    }

    // Outline.
    let mut outline = raw.outline.clone();
    if outline.is_empty() {
        return Err(c.err(
            None,
            "outline",
            "is empty: give at least 3 points [x, y] in metres",
        ));
    }
    if outline.len() < 3 {
        return Err(c.err(
            None,
            "outline",
            format!("has {} point(s); a polygon needs at least 3", outline.len()),
        ));
    }
    if let Some(i) = outline
        .iter()
        .position(|p| !p[0].is_finite() || !p[1].is_finite())
    {
        return Err(c.err(None, format!("outline[{i}]"), "is not a finite number"));
    }
    if let Some(i) = (0..outline.len()).find(|&i| outline[i] == outline[(i + 1) % outline.len()]) {
        return Err(c.err(None, format!("outline[{i}]"), "repeats the next point"));
    }
    if let Some((i, j)) = geometry::self_intersection(&outline) {
        return Err(c.err(
            None,
            "outline",
            format!(
                "is self-intersecting: edge {i} ({:?} to {:?}) crosses edge {j}",
                outline[i],
                outline[(i + 1) % outline.len()]
            ),
        ));
    }
    let area2 = geometry::signed_area2(&outline);
    if area2.abs() < 1e-4 {
        return Err(c.err(None, "outline", "encloses no area"));
    }
    if area2 < 0.0 {
        outline.reverse();
    }

    // Cloth.
    let p = raw.cloth;
    let positive = [
        ("cloth.spacing", p.spacing),
        ("cloth.mass_per_area", p.mass_per_area),
        ("cloth.thickness", p.thickness),
    ];
    for (field, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(c.err(None, field, format!("must be a positive number, not {v}")));
        }
    }
    let non_negative = [
        ("cloth.stretch_compliance", p.stretch_compliance),
        ("cloth.shear_compliance", p.shear_compliance),
        ("cloth.bend_compliance", p.bend_compliance),
        ("cloth.damping", p.damping),
    ];
    for (field, v) in non_negative {
        if !(v.is_finite() && v >= 0.0) {
            return Err(c.err(None, field, format!("must be zero or positive, not {v}")));
        }
    }
    for (field, v) in [
        ("cloth.friction", p.friction),
        ("cloth.layer_friction", p.layer_friction),
    ] {
        if !(0.0..=1.0).contains(&v) {
            return Err(c.err(None, field, format!("must lie in 0..1, not {v}")));
        }
    }
    if !(0.005..=0.1).contains(&p.spacing) {
        return Err(c.err(
            None,
            "cloth.spacing",
            format!("{} m is outside 0.005..0.1 m", p.spacing),
        ));
    }
    if p.thickness > p.spacing {
        return Err(c.err(None, "cloth.thickness", "must not exceed cloth.spacing"));
    }
    let area = area2.abs() / 2.0;
    let particles = area / (p.spacing * p.spacing);
    if !(30.0..=3000.0).contains(&particles) {
        return Err(c.err(
            None,
            "cloth.spacing",
            format!(
                "gives about {particles:.0} particles for this outline; keep it between 30 and 3000"
            ),
        ));
    }
    let pose = raw.pose;
    for (field, v) in [
        ("pose.position_jitter", pose.position_jitter),
        ("pose.rotation_jitter_deg", pose.rotation_jitter_deg),
        ("pose.wrinkle", pose.wrinkle),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(c.err(None, field, format!("must be zero or positive, not {v}")));
        }
    }
    if !(raw.time_limit_s.is_finite() && raw.time_limit_s > 0.0) {
        return Err(c.err(None, "time_limit_s", "must be a positive number of seconds"));
    }
    if !(raw.place_tolerance.is_finite() && raw.place_tolerance > 0.0) {
        return Err(c.err(
            None,
            "place_tolerance",
            "must be a positive distance in metres",
        ));
    }

    // Landmarks: inside the outline (or within one grid spacing of it).
    let inside = |q: [f64; 2]| {
        geometry::contains(&outline, q) || geometry::boundary_distance(&outline, q) <= p.spacing
    };
    if raw.landmarks.is_empty() {
        return Err(c.err(
            None,
            "landmarks",
            "is empty: name at least the points the preferences pick",
        ));
    }
    for (name, q) in &raw.landmarks {
        if !inside(*q) {
            return Err(c.err(
                None,
                format!("landmarks.{name}"),
                format!("{q:?} lies outside the outline"),
            ));
        }
    }
    let landmarks: Vec<(String, [f64; 2])> =
        raw.landmarks.iter().map(|(n, q)| (n.clone(), *q)).collect();
    let landmark = |pref: &str, field: String, name: &str| -> Result<usize, SimError> {
        landmarks
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| {
                c.err(
                    Some(pref),
                    field,
                    format!(
                        "unknown landmark `{name}` (this garment has: {})",
                        landmarks
                            .iter()
                            .map(|(n, _)| n.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )
            })
    };

    // Preferences.
    for name in raw.preferences.keys() {
        if !PREFERENCE_NAMES.contains(&name.as_str()) {
            return Err(c.err(
                Some(name),
                "preferences",
                format!(
                    "unknown preference `{name}`: a garment has exactly pref_1, pref_2 and pref_3"
                ),
            ));
        }
    }
    let mut preferences = Vec::new();
    for pname in PREFERENCE_NAMES {
        let Some(rp) = raw.preferences.get(pname) else {
            return Err(c.err(
                Some(pname),
                "preferences",
                format!("`{pname}` is missing: a garment has exactly pref_1, pref_2 and pref_3"),
            ));
        };
        if rp.description.trim().is_empty() {
            return Err(c.err(
                Some(pname),
                "description",
                "is empty: say how a person would call this fold",
            ));
        }
        if rp.steps.is_empty() {
            return Err(c.err(
                Some(pname),
                "steps",
                "is empty: a preference has at least one pick-and-place step",
            ));
        }
        let mut steps = Vec::new();
        for (si, rs) in rp.steps.iter().enumerate() {
            let used: Vec<ArmSide> = ArmSide::BOTH
                .into_iter()
                .filter(|s| match s {
                    ArmSide::Left => rs.left.is_some(),
                    ArmSide::Right => rs.right.is_some(),
                })
                .collect();
            if used != arms {
                let names =
                    |v: &[ArmSide]| v.iter().map(|a| a.name()).collect::<Vec<_>>().join(" and ");
                return Err(c.err(
                    Some(pname),
                    format!("steps[{si}]"),
                    format!(
                        "uses {} arm(s) ({}) but garment `{}` uses {} arm(s) ({}): every step gives an action for each of them",
                        used.len(),
                        if used.is_empty() { "none".to_string() } else { names(&used) },
                        raw.name,
                        arms.len(),
                        names(&arms)
                    ),
                ));
            }
            let mut actions = Vec::new();
            for side in &arms {
                let ra = match side {
                    ArmSide::Left => rs.left.as_ref(),
                    ArmSide::Right => rs.right.as_ref(),
                }
                .expect("checked above");
                let field = format!("steps[{si}].{}", side.name());
                let pick = landmark(pname, format!("{field}.pick"), &ra.pick)?;
                let t = &ra.place;
                let given =
                    t.on.is_some() as u8 + t.between.is_some() as u8 + t.point.is_some() as u8;
                if given != 1 {
                    return Err(c.err(
                        Some(pname),
                        format!("{field}.place"),
                        "give exactly one of `on`, `between` (with `at`) or `point`",
                    ));
                }
                if t.at.is_some() && t.between.is_none() {
                    return Err(c.err(
                        Some(pname),
                        format!("{field}.place.at"),
                        "only goes with `between`",
                    ));
                }
                let place = if let Some(on) = &t.on {
                    let target = landmark(pname, format!("{field}.place.on"), on)?;
                    if target == pick {
                        return Err(c.err(
                            Some(pname),
                            format!("{field}.place.on"),
                            format!("places `{on}` onto itself"),
                        ));
                    }
                    Target::On(target)
                } else if let Some([a, b]) = &t.between {
                    let ia = landmark(pname, format!("{field}.place.between[0]"), a)?;
                    let ib = landmark(pname, format!("{field}.place.between[1]"), b)?;
                    let at = t.at.unwrap_or(0.5);
                    if !(0.0..=1.0).contains(&at) {
                        return Err(c.err(
                            Some(pname),
                            format!("{field}.place.at"),
                            format!("must lie in 0..1, not {at}"),
                        ));
                    }
                    Target::Between(ia, ib, at)
                } else {
                    let q = t.point.expect("one target given");
                    if !inside(q) {
                        return Err(c.err(
                            Some(pname),
                            format!("{field}.place.point"),
                            format!("{q:?} lies outside the outline"),
                        ));
                    }
                    Target::Point(q)
                };
                let tolerance = ra.tolerance.unwrap_or(raw.place_tolerance);
                if !(tolerance.is_finite() && tolerance > 0.0) {
                    return Err(c.err(
                        Some(pname),
                        format!("{field}.tolerance"),
                        "must be a positive distance in metres",
                    ));
                }
                actions.push(Action {
                    arm: *side,
                    pick,
                    place,
                    tolerance,
                });
            }
            if actions.len() == 2 && actions[0].pick == actions[1].pick {
                return Err(c.err(
                    Some(pname),
                    format!("steps[{si}]"),
                    "both arms pick the same landmark",
                ));
            }
            steps.push(Step { actions });
        }
        preferences.push(Preference {
            name: pname.to_string(),
            description: rp.description.clone(),
            steps,
        });
    }

    Ok(Garment {
        name: raw.name,
        description: raw.description,
        arms,
        cameras: raw.cameras,
        outline,
        landmarks,
        cloth: p,
        pose,
        time_limit_s: raw.time_limit_s,
        place_tolerance: raw.place_tolerance,
        preferences,
        source: file.to_path_buf(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trousers() -> &'static str {
        BUILTIN_GARMENTS[0].1
    }

    /// Parses the trousers file with `from` replaced by `to`, expecting an error.
    fn error_with(from: &str, to: &str) -> String {
        let text = trousers();
        assert!(text.contains(from), "test edit `{from}` does not apply");
        let edited = text.replacen(from, to, 1);
        match parse_garment(&edited, Path::new("garments/edited.toml")) {
            Ok(_) => panic!("edit `{from}` -> `{to}` was accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn builtin_garments_give_nine_tasks() {
        let lib = TaskLibrary::builtin();
        let keys: Vec<String> = lib.tasks().iter().map(|t| t.key().to_string()).collect();
        assert_eq!(keys.len(), 9, "{keys:?}");
        for g in ["trousers", "sleeves", "tshirt"] {
            for p in PREFERENCE_NAMES {
                assert!(keys.contains(&format!("{g}/{p}")), "{g}/{p} missing");
            }
        }
        let t = lib.task("trousers", "pref_1").unwrap();
        assert!(!t.is_bimanual());
        assert_eq!(t.cameras(), ["birdseye", "right_wrist"]);
        let s = lib.task("sleeves", "pref_2").unwrap();
        assert!(s.is_bimanual());
        assert_eq!(s.cameras().len(), 3);
        assert!(s.pref().steps.iter().all(|st| st.actions.len() == 2));
    }

    #[test]
    fn the_files_in_assets_are_the_builtin_ones() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets");
        assert_eq!(TaskLibrary::load_dir(&dir).unwrap().garments.len(), 3);
    }

    #[test]
    fn unknown_landmark_names_file_garment_preference_and_field() {
        let e = error_with(
            "pick = \"hem_left\", place = { on = \"hem_right\" }",
            "pick = \"hem_middle\", place = { on = \"hem_right\" }",
        );
        assert!(e.contains("garments/edited.toml"), "{e}");
        assert!(e.contains("garment `trousers`"), "{e}");
        assert!(e.contains("preference `pref_1`"), "{e}");
        assert!(e.contains("steps[0].right.pick"), "{e}");
        assert!(e.contains("unknown landmark `hem_middle`"), "{e}");
    }

    #[test]
    fn unknown_place_landmark_is_reported() {
        let e = error_with(
            "place = { on = \"waist_right\" }",
            "place = { on = \"belt\" }",
        );
        assert!(
            e.contains("steps[1].right.place.on") && e.contains("`belt`"),
            "{e}"
        );
    }

    #[test]
    fn empty_outline_is_rejected() {
        let start = trousers().find("outline = [").unwrap();
        let end = start + trousers()[start..].find("]\n\n").unwrap() + 1;
        let e = error_with(&trousers()[start..end], "outline = []");
        assert!(e.contains("outline: is empty"), "{e}");
    }

    #[test]
    fn self_intersecting_outline_is_rejected() {
        let e = error_with("[0.20, -0.25], [0.18, 0.25]", "[0.18, 0.25], [0.20, -0.25]");
        assert!(e.contains("self-intersecting"), "{e}");
    }

    #[test]
    fn a_single_arm_step_on_a_bimanual_garment_is_rejected() {
        let sleeves = BUILTIN_GARMENTS[1].1;
        let edited = sleeves.replacen(
            "left = { pick = \"bottom_left\", place = { on = \"shoulder_left\" } }\n",
            "",
            1,
        );
        let e = parse_garment(&edited, Path::new("sleeves.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("preference `pref_1`") && e.contains("steps[1]"),
            "{e}"
        );
        assert!(
            e.contains("uses 1 arm(s) (right)") && e.contains("uses 2 arm(s)"),
            "{e}"
        );
    }

    #[test]
    fn a_left_arm_step_on_a_right_arm_garment_is_rejected() {
        let e = error_with(
            "right = { pick = \"hem_left\", place = { on = \"hem_right\" } }",
            "left = { pick = \"hem_left\", place = { on = \"hem_right\" } }",
        );
        assert!(e.contains("uses 1 arm(s) (left)"), "{e}");
    }

    #[test]
    fn missing_preference_typo_and_bad_values_are_rejected() {
        let renamed = trousers().replace("preferences.pref_3", "preferences.pref_4");
        let e = parse_garment(&renamed, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown preference `pref_4`"), "{e}");
        let e = error_with("friction = 0.9", "fricton = 0.9");
        assert!(
            e.contains("not a valid garment file") && e.contains("fricton"),
            "{e}"
        );
        let e = error_with("spacing = 0.02", "spacing = -0.02");
        assert!(e.contains("cloth.spacing"), "{e}");
        let e = error_with("hem_left = [-0.11, -0.25]", "hem_left = [-0.11, -0.45]");
        assert!(
            e.contains("landmarks.hem_left") && e.contains("outside the outline"),
            "{e}"
        );
        let e = error_with(
            "cameras = [\"birdseye\", \"right_wrist\"]",
            "cameras = [\"birdseye\", \"left_wrist\"]",
        );
        assert!(e.contains("cameras[1]") && e.contains("left_wrist"), "{e}");
    }

    #[test]
    fn unknown_task_names_are_clear() {
        let lib = TaskLibrary::builtin();
        let e = lib.task("socks", "pref_1").unwrap_err().to_string();
        assert!(
            e.contains("no garment `socks`") && e.contains("trousers"),
            "{e}"
        );
        let e = lib.task("tshirt", "pref_9").unwrap_err().to_string();
        assert!(e.contains("pref_9"), "{e}");
    }

    #[test]
    fn a_preference_departs_from_another_at_its_first_differing_pick_or_place() {
        let library = TaskLibrary::builtin();
        let trousers = library.garment("trousers").unwrap();
        let pref = |name: &str| trousers.preference(name).unwrap();
        // pref_2 picks hem_left as pref_1 does, then places it elsewhere: it departs once it
        // holds the pick (one gripper change). pref_3's first pick already differs.
        let right = |changes| Departure {
            arm: ArmSide::Right,
            gripper_changes: changes,
        };
        assert_eq!(pref("pref_2").departures_from(pref("pref_1")), [right(1)]);
        assert_eq!(pref("pref_3").departures_from(pref("pref_1")), [right(0)]);
        assert!(pref("pref_1").departures_from(pref("pref_1")).is_empty());
    }
}
