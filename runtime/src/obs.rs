//! The observation builder: paper eq. 1, `o = [o_core, o_veh, o_ped, o_role, o_ctx]`, for one CAV,
//! in that CAV's frame, normalised, fixed length ([`OBS_DIM`]).
//!
//! This is the only observation code of the project: the RSU, the simulator's RL interface and the
//! trainer all call [`build`]. A frame is first checked once with [`validate_frame`]; that yields a
//! [`ValidFrame`], from which [`build`] makes each CAV's [`Observation`] into memory the caller
//! owns. Nothing here allocates.
//!
//! The same values also come as tokens for the attention branch ([`Observation::tokens`]): the ego
//! token (`o_core ‖ o_role ‖ o_ctx`), one token per vehicle slot and one per pedestrian slot, with
//! a padding mask (the ego token is always present).
//!
//! # Layout (version 2)
//!
//! Frames: the *ego frame* has its origin at the CAV's box centre and its x axis along the CAV's
//! heading (y to its left). The *entry frame* has its origin at the junction centre and its x axis
//! along the CAV's route's direction of approach. After normalisation every slot is clipped to
//! `[-5, 5]`, so one wild input cannot dominate the network. Padded slots are all zero.
//!
//! | index | name | meaning | unit | normalised by |
//! |---|---|---|---|---|
//! | **o_core** | | | | |
//! | 0 | `speed` | ego speed | m/s | / 15 |
//! | 1 | `pos_x` | ego position, entry frame, along the approach | m | / 50 |
//! | 2 | `pos_y` | ego position, entry frame, to the left of the approach | m | / 50 |
//! | 3 | `heading_sin` | sin of ego heading − approach heading | – | – |
//! | 4 | `heading_cos` | cos of the same | – | – |
//! | 5 | `heading_err_sin` | sin of ego heading − route tangent at the nearest path point | – | – |
//! | 6 | `cross_track` | signed distance from the route centre line, left positive | m | / 2 |
//! | 7 | `steering` | front-wheel steering angle (V2I self-report) | rad | / 0.6 |
//! | 8 | `dist_to_junction` | arc length to where the route enters the junction; negative once in | m | / 50 |
//! | 9 | `dist_to_exit` | arc length to where the route leaves the junction; negative once out | m | / 50 |
//! | 10 | `junction_occupancy` | other road users inside the junction area | count | / 4 |
//! | 11 | `curvature_ahead` | route heading change over the next 10 m | rad | / (π/2) |
//! | 12 | `lead_present` | 1 if a vehicle is ahead on the ego's route within 100 m (below) | – | – |
//! | 13 | `lead_gap` | bumper-to-bumper gap to it along the route (0 if none) | m | / 50 |
//! | 14 | `lead_rel_speed` | its speed along the route minus the ego's (0 if none) | m/s | / 15 |
//! | **o_veh**, k = 0…7, nearest first, at `15 + 17k` | | | | |
//! | +0 | `present` | 1 if the slot holds a vehicle, else 0 | – | – |
//! | +1 | `rel_x` | position, ego frame | m | / 50 |
//! | +2 | `rel_y` | position, ego frame | m | / 50 |
//! | +3 | `rel_vx` | velocity minus ego velocity, ego frame | m/s | / 15 |
//! | +4 | `rel_vy` | the same, lateral | m/s | / 15 |
//! | +5 | `rel_heading_sin` | sin of its heading − ego heading | – | – |
//! | +6 | `rel_heading_cos` | cos of the same | – | – |
//! | +7 | `length` | box length | m | / 5 |
//! | +8 | `width` | box width | m | / 2.5 |
//! | +9 | `is_cav` | 1 if a CAV report names this object | – | – |
//! | +10 | `conflict` | 1 if a route it may be on meets the ego's route ahead of both (below) | – | – |
//! | +11 | `has_priority` | 1 if there the ego must give way to it | – | – |
//! | +12 | `gives_way` | 1 if there it must give way to the ego | – | – |
//! | +13 | `merge` | 1 if the two routes merge into one exit lane rather than cross | – | – |
//! | +14 | `ego_to_conflict` | ego's arc length to where the conflict starts; negative inside | m | / 50 |
//! | +15 | `other_to_conflict` | its arc length to where the conflict starts on its route | m | / 50 |
//! | +16 | `other_eta` | its time to the conflict at its speed (0 once in it), at most 10 s | s | / 5 |
//! | **o_ped**, p = 0…3, nearest first, at `151 + 6p` | | | | |
//! | +0 | `present` | 1 if the slot holds a pedestrian | – | – |
//! | +1 | `distance` | distance from the ego centre | m | / 30 |
//! | +2 | `bearing_sin` | sin of its bearing in the ego frame | – | – |
//! | +3 | `bearing_cos` | cos of its bearing | – | – |
//! | +4 | `speed` | walking speed | m/s | / 2 |
//! | +5 | `closing_speed` | rate at which the distance shrinks (relative velocity) | m/s | / 2 |
//! | **o_role** | | | | |
//! | 175–177 | `left`, `straight`, `right` | one-hot of the CAV's role | – | – |
//! | **o_ctx** | | | | |
//! | 178 | `cav_count` | CAVs in the frame | count | / 8 |
//! | 179 | `road_users` | objects in the frame | count | / 64 |
//! | 180 | `junction_radius` | radius covering the junction area | m | / 30 |
//! | 181 | `approaches` | roads meeting at the junction | count | / 4 |
//!
//! **The leader** (12–14) is the nearest vehicle ahead in the ego's lane: its centre within
//! 1.6 m of the ego route's centre line, ahead of the ego along it, heading within 0.6 rad of the
//! line's. The vehicle slots hold it too, but at whichever slot its distance gives, among the
//! oncoming and crossing traffic; these three keep car following in fixed places.
//!
//! **Right of way** (+10 … +16) comes from the map's conflict table
//! ([`JunctionGeometry::conflict`]): where the ego's route and another's meet, and who gives way
//! there by the map's rules. The route a vehicle drives is its V2I report's if it is a CAV;
//! otherwise every route whose centre line is within 1.2 m of it (1.6 m inside the junction, where
//! the paths fan out) and within 0.6 rad of its heading, without turns it is too fast to take (the
//! safety filter's test, [`crate::safety::TURN_LAT_ACCEL_MPS2`]), at most three, nearest first.
//! A conflict counts while neither has passed its end; of several, the one the vehicle reaches
//! first. A vehicle on no route, or one whose route does not meet the ego's, has all seven at 0, as
//! on a map without a conflict table.
//!
//! "Vehicles" are all objects that are not pedestrians (cars, trucks and buses, bicycles, and
//! unknown detections, which are treated as vehicle-sized obstacles). The map enters `o_ctx` through
//! its geometry, not through an arbitrary id, so an unseen map gets meaningful values.
//!
//! The layout has a version and a hash ([`LAYOUT_DESCRIPTION`], [`LAYOUT_HASH`]); a weight file
//! records the hash it was trained on and the runtime refuses another.
//!
//! ```
//! use runtime::obs::{build, validate_frame, Observation, OBS_DIM};
//! use runtime::synthetic;
//!
//! let map = synthetic::cross_map();
//! let frame = synthetic::busy_frame(1, 3, 40, &map);
//! let valid = validate_frame(&frame).unwrap();
//! let mut o = Observation::ZERO;
//! build(&valid, 0, &map, &mut o).unwrap();
//! assert_eq!(o.values.len(), OBS_DIM);
//! assert!(o.values.iter().all(|v| v.is_finite()));
//! ```

use core::fmt;

use crate::geometry::{wrap_angle, JunctionGeometry, RoutePath};
use crate::wire::{BevFrame, BevObject, ObjectClass, MAX_CAVS, MAX_OBJECTS};

/// Vehicle slots (K nearest vehicles).
pub const K_VEH: usize = 8;
/// Pedestrian slots (P nearest pedestrians).
pub const P_PED: usize = 4;
/// Length of `o_core`.
pub const CORE_DIM: usize = 15;
/// Features per vehicle slot.
pub const VEH_DIM: usize = 17;
/// Features per pedestrian slot.
pub const PED_DIM: usize = 6;
/// Length of `o_role`.
pub const ROLE_DIM: usize = 3;
/// Length of `o_ctx`.
pub const CTX_DIM: usize = 4;
/// Where `o_veh` starts.
pub const VEH_AT: usize = CORE_DIM;
/// Where `o_ped` starts.
pub const PED_AT: usize = VEH_AT + K_VEH * VEH_DIM;
/// Where `o_role` starts.
pub const ROLE_AT: usize = PED_AT + P_PED * PED_DIM;
/// Where `o_ctx` starts.
pub const CTX_AT: usize = ROLE_AT + ROLE_DIM;
/// Length of the flat observation.
pub const OBS_DIM: usize = CTX_AT + CTX_DIM;
/// Features of the ego token (`o_core ‖ o_role ‖ o_ctx`).
pub const EGO_DIM: usize = CORE_DIM + ROLE_DIM + CTX_DIM;
/// Tokens: ego, vehicles, pedestrians.
pub const N_TOKENS: usize = 1 + K_VEH + P_PED;
/// The layout version.
pub const LAYOUT_VERSION: u32 = 2;

/// Every normalised slot is clipped to `[-CLIP, CLIP]`.
pub const CLIP: f32 = 5.0;
const D_NORM: f32 = 50.0;
const V_NORM: f32 = 15.0;
const PED_D_NORM: f32 = 30.0;
const PED_V_NORM: f32 = 2.0;
const STEER_NORM: f32 = 0.6;
const LOOKAHEAD_M: f32 = 10.0;
/// A vehicle drives a route whose centre line is within this before the junction, m ...
const MATCH_M: f32 = crate::safety::ROUTE_MATCH_M;
/// ... or within this inside the junction, where paths fan out, m ...
const MATCH_IN_JUNCTION_M: f32 = 1.6;
/// ... and whose heading is within this of its own, rad.
const MATCH_RAD: f32 = crate::safety::ROUTE_MATCH_RAD;
/// Most routes considered per vehicle.
const MAX_MATCHES: usize = 3;
/// A leader is within this of the ego route's centre line, m ...
const LEAD_LATERAL_M: f32 = 1.6;
/// ... and at most this far ahead, m (centre to centre, along the route).
const LEAD_RANGE_M: f32 = 100.0;
/// The time to a conflict is capped at this, s ...
const ETA_CAP_S: f32 = 10.0;
/// ... and normalised by this.
const ETA_NORM_S: f32 = 5.0;

/// The layout, as text: its version and every slot's name in order. Its hash is
/// [`LAYOUT_HASH`]; change a slot and both change.
pub const LAYOUT_DESCRIPTION: &str = "rsu-obs v2;\
core:speed,pos_x,pos_y,heading_sin,heading_cos,heading_err_sin,cross_track,steering,\
dist_to_junction,dist_to_exit,junction_occupancy,curvature_ahead,lead_present,lead_gap,lead_rel_speed;\
veh[8]:present,rel_x,rel_y,rel_vx,rel_vy,rel_heading_sin,rel_heading_cos,length,width,is_cav,\
conflict,has_priority,gives_way,merge,ego_to_conflict,other_to_conflict,other_eta;\
ped[4]:present,distance,bearing_sin,bearing_cos,speed,closing_speed;\
role:left,straight,right;\
ctx:cav_count,road_users,junction_radius,approaches";

/// 64-bit FNV-1a hash of [`LAYOUT_DESCRIPTION`].
pub const LAYOUT_HASH: u64 = fnv1a(LAYOUT_DESCRIPTION.as_bytes());

/// Layout version 1's hash (no right-of-way features): weight files trained on it are refused with
/// a message that names it.
pub const LAYOUT_HASH_V1: u64 = 0x6cfd_3165_c268_93ff;

/// The layouts this project has had, as `(version, hash)`, oldest first; the last is this one.
pub const KNOWN_LAYOUTS: [(u32, u64); 2] = [(1, LAYOUT_HASH_V1), (LAYOUT_VERSION, LAYOUT_HASH)];

/// 64-bit FNV-1a hash.
pub const fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
        i += 1;
    }
    h
}

/// One CAV's observation: the flat vector of eq. 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// The slots, as in the module's table.
    pub values: [f32; OBS_DIM],
}

/// The token view of an observation, for the attention branch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tokens {
    /// The ego token: `o_core ‖ o_role ‖ o_ctx`.
    pub ego: [f32; EGO_DIM],
    /// One token per vehicle slot.
    pub veh: [[f32; VEH_DIM]; K_VEH],
    /// One token per pedestrian slot.
    pub ped: [[f32; PED_DIM]; P_PED],
    /// Padding mask in token order (ego, vehicles, pedestrians): `true` for present tokens.
    pub mask: [bool; N_TOKENS],
}

impl Observation {
    /// All zeros.
    pub const ZERO: Observation = Observation {
        values: [0.0; OBS_DIM],
    };

    /// `o_core`.
    pub fn core(&self) -> &[f32] {
        &self.values[..CORE_DIM]
    }

    /// Vehicle slot `k` of `o_veh`.
    pub fn veh(&self, k: usize) -> &[f32] {
        &self.values[VEH_AT + k * VEH_DIM..VEH_AT + (k + 1) * VEH_DIM]
    }

    /// Pedestrian slot `p` of `o_ped`.
    pub fn ped(&self, p: usize) -> &[f32] {
        &self.values[PED_AT + p * PED_DIM..PED_AT + (p + 1) * PED_DIM]
    }

    /// `o_role`.
    pub fn role(&self) -> &[f32] {
        &self.values[ROLE_AT..ROLE_AT + ROLE_DIM]
    }

    /// `o_ctx`.
    pub fn ctx(&self) -> &[f32] {
        &self.values[CTX_AT..CTX_AT + CTX_DIM]
    }

    /// Writes the ego token (`o_core ‖ o_role ‖ o_ctx`) into `out`.
    pub fn ego_token(&self, out: &mut [f32; EGO_DIM]) {
        out[..CORE_DIM].copy_from_slice(self.core());
        out[CORE_DIM..CORE_DIM + ROLE_DIM].copy_from_slice(self.role());
        out[CORE_DIM + ROLE_DIM..].copy_from_slice(self.ctx());
    }

    /// The padding mask in token order: the ego token, then each slot's `present` flag.
    pub fn mask(&self) -> [bool; N_TOKENS] {
        let mut m = [false; N_TOKENS];
        m[0] = true;
        for k in 0..K_VEH {
            m[1 + k] = self.values[VEH_AT + k * VEH_DIM] > 0.5;
        }
        for p in 0..P_PED {
            m[1 + K_VEH + p] = self.values[PED_AT + p * PED_DIM] > 0.5;
        }
        m
    }

    /// The token view.
    pub fn tokens(&self) -> Tokens {
        let mut t = Tokens {
            ego: [0.0; EGO_DIM],
            veh: [[0.0; VEH_DIM]; K_VEH],
            ped: [[0.0; PED_DIM]; P_PED],
            mask: self.mask(),
        };
        self.ego_token(&mut t.ego);
        for k in 0..K_VEH {
            t.veh[k].copy_from_slice(self.veh(k));
        }
        for p in 0..P_PED {
            t.ped[p].copy_from_slice(self.ped(p));
        }
        t
    }
}

/// A field of a [`BevObject`], named in errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectField {
    /// `x` or `y`.
    Position,
    /// `heading`.
    Heading,
    /// `vx` or `vy`.
    Velocity,
    /// `length` or `width`.
    Extent,
    /// `pos_std`.
    PosStd,
    /// `quality`.
    Quality,
}

impl fmt::Display for ObjectField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ObjectField::Position => "position",
            ObjectField::Heading => "heading",
            ObjectField::Velocity => "velocity",
            ObjectField::Extent => "extent",
            ObjectField::PosStd => "pos_std",
            ObjectField::Quality => "quality",
        })
    }
}

/// Why a frame, or one CAV's part of it, cannot be observed.
///
/// Frame-level errors ([`validate_frame`]) make the whole frame unusable; CAV-level errors
/// ([`build`]) concern one CAV's report and leave the others usable ([`ObsError::cav_id`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObsError {
    /// `object_count` is over [`MAX_OBJECTS`].
    TooManyObjects {
        /// The count in the frame.
        count: u32,
    },
    /// `cav_count` is over [`MAX_CAVS`].
    TooManyCavs {
        /// The count in the frame.
        count: u32,
    },
    /// An object field is NaN or infinite.
    NonFinite {
        /// The object's index in the frame.
        object: u8,
        /// The field.
        field: ObjectField,
    },
    /// An object field is finite but physically impossible (documented limits in
    /// [`validate_frame`]).
    OutOfRange {
        /// The object's index in the frame.
        object: u8,
        /// The field.
        field: ObjectField,
    },
    /// An object's class code is not an [`ObjectClass`].
    UnknownClass {
        /// The object's index in the frame.
        object: u8,
        /// The code.
        code: u8,
    },
    /// Two objects share an id.
    DuplicateObjectId {
        /// The id.
        id: u32,
    },
    /// Two CAV reports share a CAV id.
    DuplicateCavId {
        /// The id.
        cav_id: u32,
    },
    /// The CAV index passed to [`build`] is not a report of the frame.
    NoSuchCav {
        /// The index.
        index: u8,
    },
    /// A CAV's report names an object that is not in the frame.
    CavObjectMissing {
        /// The CAV.
        cav_id: u32,
        /// The object it names.
        object_id: u32,
    },
    /// A CAV's role code is not left / straight / right.
    BadRole {
        /// The CAV.
        cav_id: u32,
        /// The code.
        code: u8,
    },
    /// A CAV's steering angle is NaN, infinite or beyond ±1.2 rad.
    BadSteering {
        /// The CAV.
        cav_id: u32,
    },
    /// The map has no route from the CAV's entry to its exit.
    UnknownRoute {
        /// The CAV.
        cav_id: u32,
        /// Entry approach.
        entry: u8,
        /// Exit approach.
        exit: u8,
    },
    /// A CAV's own object is a pedestrian.
    CavIsPedestrian {
        /// The CAV.
        cav_id: u32,
    },
}

impl ObsError {
    /// The CAV a CAV-level error concerns; `None` for frame-level errors.
    pub fn cav_id(&self) -> Option<u32> {
        match *self {
            ObsError::CavObjectMissing { cav_id, .. }
            | ObsError::BadRole { cav_id, .. }
            | ObsError::BadSteering { cav_id }
            | ObsError::UnknownRoute { cav_id, .. }
            | ObsError::CavIsPedestrian { cav_id } => Some(cav_id),
            _ => None,
        }
    }
}

impl fmt::Display for ObsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            ObsError::TooManyObjects { count } => {
                write!(f, "frame has {count} objects, capacity is {MAX_OBJECTS}")
            }
            ObsError::TooManyCavs { count } => {
                write!(f, "frame has {count} CAV reports, capacity is {MAX_CAVS}")
            }
            ObsError::NonFinite { object, field } => {
                write!(f, "object #{object}: {field} is NaN or infinite")
            }
            ObsError::OutOfRange { object, field } => {
                write!(f, "object #{object}: {field} out of physical range")
            }
            ObsError::UnknownClass { object, code } => {
                write!(f, "object #{object}: unknown class code {code}")
            }
            ObsError::DuplicateObjectId { id } => write!(f, "object id {id} appears twice"),
            ObsError::DuplicateCavId { cav_id } => write!(f, "CAV id {cav_id} appears twice"),
            ObsError::NoSuchCav { index } => write!(f, "no CAV report #{index} in the frame"),
            ObsError::CavObjectMissing { cav_id, object_id } => write!(
                f,
                "CAV {cav_id}: its object {object_id} is not in the frame"
            ),
            ObsError::BadRole { cav_id, code } => {
                write!(f, "CAV {cav_id}: unknown role code {code}")
            }
            ObsError::BadSteering { cav_id } => {
                write!(f, "CAV {cav_id}: steering angle NaN or beyond 1.2 rad")
            }
            ObsError::UnknownRoute {
                cav_id,
                entry,
                exit,
            } => write!(f, "CAV {cav_id}: the map has no route {entry} -> {exit}"),
            ObsError::CavIsPedestrian { cav_id } => {
                write!(f, "CAV {cav_id}: its object is classed as a pedestrian")
            }
        }
    }
}

/// A frame that passed [`validate_frame`]: counts within capacity, every object field finite and
/// in range, known classes, unique ids.
#[derive(Clone, Copy, Debug)]
pub struct ValidFrame<'a> {
    frame: &'a BevFrame,
}

impl<'a> ValidFrame<'a> {
    /// The frame.
    pub fn frame(&self) -> &'a BevFrame {
        self.frame
    }
}

/// Largest coordinate accepted, m.
pub const MAX_COORD_M: f32 = 100_000.0;
/// Largest speed accepted, m/s.
pub const MAX_SPEED_MPS: f32 = 70.0;
/// Largest box length accepted, m.
pub const MAX_LENGTH_M: f32 = 30.0;
/// Largest box width accepted, m.
pub const MAX_WIDTH_M: f32 = 6.0;
/// Largest position standard deviation accepted, m.
pub const MAX_POS_STD_M: f32 = 50.0;
/// Largest steering angle accepted, rad.
pub const MAX_STEERING_RAD: f32 = 1.2;

/// Checks the frame-level rules: `object_count ≤ 64`, `cav_count ≤ 8`; for every object all fields
/// finite, `|x|, |y| ≤ 100 km`, `|heading| ≤ 4π`, speed ≤ 70 m/s, `0 < length ≤ 30 m`,
/// `0 < width ≤ 6 m`, `0 ≤ pos_std ≤ 50 m`, `0 ≤ quality ≤ 1`, a known class; object ids and CAV
/// ids unique. Returns the first rule broken.
pub fn validate_frame(frame: &BevFrame) -> Result<ValidFrame<'_>, ObsError> {
    if frame.object_count as usize > MAX_OBJECTS {
        return Err(ObsError::TooManyObjects {
            count: frame.object_count,
        });
    }
    if frame.cav_count as usize > MAX_CAVS {
        return Err(ObsError::TooManyCavs {
            count: frame.cav_count,
        });
    }
    let objects = frame.objects();
    // Duplicate ids: a 1024-bit filter of the ids seen so far; only a hit is checked by a scan.
    let mut seen = [0u64; 16];
    for (i, o) in objects.iter().enumerate() {
        check_object(i as u8, o)?;
        let h = (o.id.wrapping_mul(0x9E37_79B1) >> 22) as usize;
        let (word, bit) = (h / 64, 1u64 << (h % 64));
        if seen[word] & bit != 0 && objects[..i].iter().any(|p| p.id == o.id) {
            return Err(ObsError::DuplicateObjectId { id: o.id });
        }
        seen[word] |= bit;
    }
    let cavs = frame.cavs();
    for (i, c) in cavs.iter().enumerate() {
        if cavs[..i].iter().any(|d| d.cav_id == c.cav_id) {
            return Err(ObsError::DuplicateCavId { cav_id: c.cav_id });
        }
    }
    Ok(ValidFrame { frame })
}

fn check_object(i: u8, o: &BevObject) -> Result<(), ObsError> {
    let fields = [
        (ObjectField::Position, o.x, o.y),
        (ObjectField::Heading, o.heading, 0.0),
        (ObjectField::Velocity, o.vx, o.vy),
        (ObjectField::Extent, o.length, o.width),
        (ObjectField::PosStd, o.pos_std, 0.0),
        (ObjectField::Quality, o.quality, 0.0),
    ];
    for (field, a, b) in fields {
        if !(a.is_finite() && b.is_finite()) {
            return Err(ObsError::NonFinite { object: i, field });
        }
    }
    let out = |field| Err(ObsError::OutOfRange { object: i, field });
    if o.x.abs() > MAX_COORD_M || o.y.abs() > MAX_COORD_M {
        return out(ObjectField::Position);
    }
    if o.heading.abs() > 4.0 * core::f32::consts::PI {
        return out(ObjectField::Heading);
    }
    if o.speed() > MAX_SPEED_MPS {
        return out(ObjectField::Velocity);
    }
    if !(o.length > 0.0 && o.length <= MAX_LENGTH_M && o.width > 0.0 && o.width <= MAX_WIDTH_M) {
        return out(ObjectField::Extent);
    }
    if !(0.0..=MAX_POS_STD_M).contains(&o.pos_std) {
        return out(ObjectField::PosStd);
    }
    if !(0.0..=1.0).contains(&o.quality) {
        return out(ObjectField::Quality);
    }
    if o.class().is_none() {
        return Err(ObsError::UnknownClass {
            object: i,
            code: o.class,
        });
    }
    Ok(())
}

#[inline]
fn clip(x: f32) -> f32 {
    x.clamp(-CLIP, CLIP)
}

/// Keeps the `N` smallest keys seen, sorted ascending, each with an index and a value; ties keep
/// the earlier offer.
struct Nearest<const N: usize> {
    d2: [f32; N],
    idx: [u8; N],
    extra: [f32; N],
    len: usize,
}

impl<const N: usize> Nearest<N> {
    fn new() -> Self {
        Nearest {
            d2: [f32::INFINITY; N],
            idx: [0; N],
            extra: [0.0; N],
            len: 0,
        }
    }

    fn offer(&mut self, d2: f32, idx: u8) {
        self.offer_at(d2, idx, 0.0);
    }

    fn offer_at(&mut self, d2: f32, idx: u8, extra: f32) {
        if self.len == N && d2 >= self.d2[N - 1] {
            return;
        }
        let mut at = self.len.min(N - 1);
        if self.len < N {
            self.len += 1;
        }
        while at > 0 && self.d2[at - 1] > d2 {
            self.d2[at] = self.d2[at - 1];
            self.idx[at] = self.idx[at - 1];
            self.extra[at] = self.extra[at - 1];
            at -= 1;
        }
        self.d2[at] = d2;
        self.idx[at] = idx;
        self.extra[at] = extra;
    }

    fn indices(&self) -> &[u8] {
        &self.idx[..self.len]
    }
}

/// Builds the observation of CAV report number `cav` of a validated frame into `out`.
///
/// CAV-level problems (the CAV's object missing or a pedestrian, a bad role or steering angle, a
/// route the map does not have) are errors naming the CAV; `out` is then left zeroed.
pub fn build(
    frame: &ValidFrame<'_>,
    cav: usize,
    map: &impl JunctionGeometry,
    out: &mut Observation,
) -> Result<(), ObsError> {
    let f = frame.frame;
    out.values = [0.0; OBS_DIM];
    let report = f.cavs().get(cav).ok_or(ObsError::NoSuchCav {
        index: cav.min(255) as u8,
    })?;
    let cav_id = report.cav_id;
    let role = report.role().ok_or(ObsError::BadRole {
        cav_id,
        code: report.role,
    })?;
    if !(report.steering.is_finite() && report.steering.abs() <= MAX_STEERING_RAD) {
        return Err(ObsError::BadSteering { cav_id });
    }
    let objects = f.objects();
    let ego_i = objects
        .iter()
        .position(|o| o.id == report.object_id)
        .ok_or(ObsError::CavObjectMissing {
            cav_id,
            object_id: report.object_id,
        })?;
    let ego = &objects[ego_i];
    if ego.class() == Some(ObjectClass::Pedestrian) {
        return Err(ObsError::CavIsPedestrian { cav_id });
    }
    let route = map
        .route(report.route_entry, report.route_exit)
        .ok_or(ObsError::UnknownRoute {
            cav_id,
            entry: report.route_entry,
            exit: report.route_exit,
        })?;

    let v = &mut out.values;
    let (sin_e, cos_e) = ego.heading.sin_cos();
    let to_ego = |dx: f32, dy: f32| (cos_e * dx + sin_e * dy, -sin_e * dx + cos_e * dy);

    // o_core
    let proj = route.project([ego.x, ego.y]);
    let ego_route = map.route_index(report.route_entry, report.route_exit);
    let c = map.centre();
    let entry_h = route.entry_heading();
    let (sin_a, cos_a) = entry_h.sin_cos();
    let (dx, dy) = (ego.x - c[0], ego.y - c[1]);
    let rel_h = wrap_angle(ego.heading - entry_h);
    // Objects beyond the covering circle cannot be inside: skip the polygon test for them.
    let r2 = map.radius() * map.radius();
    let occupancy = objects
        .iter()
        .enumerate()
        .filter(|&(i, o)| {
            let d2 = (o.x - c[0]).powi(2) + (o.y - c[1]).powi(2);
            i != ego_i && d2 <= r2 && map.contains([o.x, o.y])
        })
        .count();
    let ahead = wrap_angle(route.heading_at(proj.s + LOOKAHEAD_M) - proj.heading);
    v[0] = ego.speed() / V_NORM;
    v[1] = (cos_a * dx + sin_a * dy) / D_NORM;
    v[2] = (-sin_a * dx + cos_a * dy) / D_NORM;
    v[3] = rel_h.sin();
    v[4] = rel_h.cos();
    v[5] = wrap_angle(ego.heading - proj.heading).sin();
    v[6] = proj.lateral / 2.0;
    v[7] = report.steering / STEER_NORM;
    v[8] = (route.s_entry() - proj.s) / D_NORM;
    v[9] = (route.s_exit() - proj.s) / D_NORM;
    v[10] = occupancy as f32 / 4.0;
    v[11] = ahead / core::f32::consts::FRAC_PI_2;
    if let Some((gap, rel_speed)) = leader(objects, ego_i, route, proj.s) {
        v[12] = 1.0;
        v[13] = gap / D_NORM;
        v[14] = rel_speed / V_NORM;
    }

    // o_veh and o_ped: nearest first.
    let mut veh = Nearest::<K_VEH>::new();
    let mut ped = Nearest::<P_PED>::new();
    for (i, o) in objects.iter().enumerate() {
        if i == ego_i {
            continue;
        }
        let d2 = (o.x - ego.x).powi(2) + (o.y - ego.y).powi(2);
        if o.class() == Some(ObjectClass::Pedestrian) {
            ped.offer(d2, i as u8);
        } else {
            veh.offer(d2, i as u8);
        }
    }
    for (k, &i) in veh.indices().iter().enumerate() {
        let o = &objects[i as usize];
        let s = &mut v[VEH_AT + k * VEH_DIM..VEH_AT + (k + 1) * VEH_DIM];
        let (rx, ry) = to_ego(o.x - ego.x, o.y - ego.y);
        let (rvx, rvy) = to_ego(o.vx - ego.vx, o.vy - ego.vy);
        let dh = wrap_angle(o.heading - ego.heading);
        let is_cav = f.cavs().iter().any(|r| r.object_id == o.id);
        s[0] = 1.0;
        s[1] = rx / D_NORM;
        s[2] = ry / D_NORM;
        s[3] = rvx / V_NORM;
        s[4] = rvy / V_NORM;
        s[5] = dh.sin();
        s[6] = dh.cos();
        s[7] = o.length / 5.0;
        s[8] = o.width / 2.5;
        s[9] = if is_cav { 1.0 } else { 0.0 };
        if let Some(ego_route) = ego_route {
            right_of_way(f, o, (ego_route, proj.s), map, &mut s[10..17]);
        }
    }
    for (p, &i) in ped.indices().iter().enumerate() {
        let o = &objects[i as usize];
        let s = &mut v[PED_AT + p * PED_DIM..PED_AT + (p + 1) * PED_DIM];
        let (rx, ry) = to_ego(o.x - ego.x, o.y - ego.y);
        let dist = (rx * rx + ry * ry).sqrt();
        let (bs, bc, closing) = if dist > 1e-3 {
            let (rvx, rvy) = to_ego(o.vx - ego.vx, o.vy - ego.vy);
            (ry / dist, rx / dist, -(rx * rvx + ry * rvy) / dist)
        } else {
            (0.0, 1.0, 0.0)
        };
        s[0] = 1.0;
        s[1] = dist / PED_D_NORM;
        s[2] = bs;
        s[3] = bc;
        s[4] = o.speed() / PED_V_NORM;
        s[5] = closing / PED_V_NORM;
    }

    // o_role and o_ctx
    v[ROLE_AT + role as usize] = 1.0;
    v[CTX_AT] = f.cavs().len() as f32 / MAX_CAVS as f32;
    v[CTX_AT + 1] = objects.len() as f32 / MAX_OBJECTS as f32;
    v[CTX_AT + 2] = map.radius() / 30.0;
    v[CTX_AT + 3] = map.approach_count() as f32 / 4.0;

    for x in v.iter_mut() {
        *x = clip(*x);
    }
    Ok(())
}

/// The nearest vehicle ahead of the ego (object `ego_i`, at arc length `s_e` of its route) in
/// its lane, as (bumper-to-bumper gap, speed along the route minus the ego's); see the module's
/// "The leader".
fn leader(objects: &[BevObject], ego_i: usize, route: &RoutePath, s_e: f32) -> Option<(f32, f32)> {
    let ego = &objects[ego_i];
    let ego_along = ego.vx * ego.heading.cos() + ego.vy * ego.heading.sin();
    let mut best: Option<(f32, f32, f32)> = None;
    for (i, o) in objects.iter().enumerate() {
        if i == ego_i
            || o.class() == Some(ObjectClass::Pedestrian)
            || !route.may_be_within([o.x, o.y], LEAD_LATERAL_M)
        {
            continue;
        }
        let q = route.project([o.x, o.y]);
        let ahead = q.s - s_e;
        if q.lateral.abs() > LEAD_LATERAL_M
            || ahead <= 0.0
            || ahead > LEAD_RANGE_M
            || wrap_angle(o.heading - q.heading).abs() > MATCH_RAD
            || best.is_some_and(|b| ahead >= b.0)
        {
            continue;
        }
        let along = o.vx * q.heading.cos() + o.vy * q.heading.sin();
        let gap = ahead - (ego.length + o.length) / 2.0;
        best = Some((ahead, gap, along - ego_along));
    }
    best.map(|b| (b.1, b.2))
}

/// The routes vehicle `o` may be on, as `(route index, arc length on it)`, nearest first: its
/// CAV report's route, or the routes it matches (see the module's "Right of way").
fn routes_of(f: &BevFrame, o: &BevObject, map: &impl JunctionGeometry) -> Nearest<MAX_MATCHES> {
    let mut found = Nearest::<MAX_MATCHES>::new();
    let p = [o.x, o.y];
    if let Some(r) = f.cavs().iter().find(|r| r.object_id == o.id) {
        if let Some((k, route)) = map
            .route_index(r.route_entry, r.route_exit)
            .and_then(|k| Some((k, map.route_by_index(k)?)))
        {
            found.offer_at(0.0, k as u8, route.project(p).s);
        }
        return found;
    }
    let v = o.speed();
    for k in 0..map.route_count().min(u8::MAX as usize) {
        let Some(route) = map.route_by_index(k) else {
            continue;
        };
        if !route.may_be_within(p, MATCH_IN_JUNCTION_M) {
            continue;
        }
        let q = route.project(p);
        let tol = if q.s >= route.s_entry() {
            MATCH_IN_JUNCTION_M
        } else {
            MATCH_M
        };
        if q.lateral.abs() > tol
            || wrap_angle(o.heading - q.heading).abs() > MATCH_RAD
            || q.s >= route.length()
        {
            continue;
        }
        // Too fast to brake to the turn's speed by the entry: not turning (the filter's test).
        let kmax = route.max_curvature();
        let to_entry = (route.s_entry() - q.s - o.length / 2.0).max(0.0);
        if kmax > 0.0
            && v * v
                > crate::safety::TURN_LAT_ACCEL_MPS2 / kmax
                    + 2.0 * crate::safety::TURN_DECEL_MPS2 * to_entry
                    + crate::safety::TURN_SPEED_SLACK
        {
            continue;
        }
        found.offer_at(q.lateral.abs(), k as u8, q.s);
    }
    found
}

/// Writes slot features +10 … +16 (the module's "Right of way") for vehicle `o` against the ego on
/// route `ego.0` at arc length `ego.1`.
fn right_of_way(
    f: &BevFrame,
    o: &BevObject,
    (ego_route, s_e): (usize, f32),
    map: &impl JunctionGeometry,
    out: &mut [f32],
) {
    let routes = routes_of(f, o, map);
    let mut best: Option<(f32, crate::geometry::RouteConflict, f32)> = None;
    for (i, &k) in routes.indices().iter().enumerate() {
        let s_o = routes.extra[i];
        let Some(c) = map.conflict(ego_route, usize::from(k)) else {
            continue;
        };
        if s_e > c.a_span[1] || s_o > c.b_span[1] {
            continue;
        }
        let to = c.b_span[0] - s_o;
        if best.is_none_or(|b| to < b.0) {
            best = Some((to, c, s_o));
        }
    }
    let Some((to, c, _)) = best else {
        return;
    };
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    out[0] = 1.0;
    out[1] = flag(c.a_yields);
    out[2] = flag(c.b_yields);
    out[3] = flag(c.merge);
    out[4] = (c.a_span[0] - s_e) / D_NORM;
    out[5] = to / D_NORM;
    out[6] = (to.max(0.0) / o.speed().max(0.1)).min(ETA_CAP_S) / ETA_NORM_S;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;
    use crate::wire::CavReport;
    use weights::Role;

    #[test]
    fn layout_description_names_every_slot_once() {
        let mut count = 0;
        for group in LAYOUT_DESCRIPTION.split(';').skip(1) {
            let (head, names) = group.split_once(':').unwrap();
            let repeat = head
                .split_once('[')
                .map(|(_, n)| n.trim_end_matches(']').parse::<usize>().unwrap())
                .unwrap_or(1);
            count += repeat * names.split(',').count();
        }
        assert_eq!(count, OBS_DIM);
        assert_eq!(EGO_DIM + K_VEH * VEH_DIM + P_PED * PED_DIM, OBS_DIM);
        assert_eq!((PED_AT, ROLE_AT, CTX_AT, OBS_DIM), (151, 175, 178, 182));
        assert_eq!(KNOWN_LAYOUTS.last(), Some(&(LAYOUT_VERSION, LAYOUT_HASH)));
        assert!(KNOWN_LAYOUTS.iter().filter(|l| l.1 == LAYOUT_HASH).count() == 1);
        assert_eq!(LAYOUT_HASH, fnv1a(LAYOUT_DESCRIPTION.as_bytes()));
        assert_ne!(LAYOUT_HASH, fnv1a(b"rsu-obs v0"));
    }

    #[test]
    fn nearest_keeps_the_smallest_in_order() {
        let mut n = Nearest::<3>::new();
        for (i, d) in [5.0, 1.0, 4.0, 0.5, 9.0, 1.0].into_iter().enumerate() {
            n.offer(d, i as u8);
        }
        assert_eq!(n.indices(), &[3, 1, 5]);
    }

    #[test]
    fn a_known_scene_gives_the_documented_values() {
        let map = synthetic::cross_map();
        let mut f = BevFrame::EMPTY;
        // Ego on approach 0 (east arm), driving west towards the centre, 20 m from the centre.
        let (entry, exit) = (0u8, 2u8); // straight through
        let route = map.route(entry, exit).unwrap();
        let start = route.points()[0];
        let h = route.entry_heading();
        let ego_pos = [
            start[0] + h.cos() * (route.s_entry() - 10.0),
            start[1] + h.sin() * (route.s_entry() - 10.0),
        ];
        let car = |id, x: f32, y: f32, heading: f32, speed: f32, class| BevObject {
            id,
            class,
            x,
            y,
            heading,
            vx: speed * heading.cos(),
            vy: speed * heading.sin(),
            length: 4.5,
            width: 1.8,
            quality: 1.0,
            ..BevObject::EMPTY
        };
        f.push_object(car(10, ego_pos[0], ego_pos[1], h, 7.5, 1))
            .unwrap();
        // A vehicle 10 m straight ahead of the ego, same heading, standing.
        f.push_object(car(
            11,
            ego_pos[0] + 10.0 * h.cos(),
            ego_pos[1] + 10.0 * h.sin(),
            h,
            0.0,
            1,
        ))
        .unwrap();
        // A pedestrian 3 m to the ego's left, walking towards it at 1.5 m/s.
        let left = h + core::f32::consts::FRAC_PI_2;
        let mut p = car(
            12,
            ego_pos[0] + 3.0 * left.cos(),
            ego_pos[1] + 3.0 * left.sin(),
            left + core::f32::consts::PI,
            1.5,
            4,
        );
        p.length = 0.5;
        p.width = 0.5;
        f.push_object(p).unwrap();
        f.push_cav(CavReport {
            cav_id: 1,
            object_id: 10,
            route_entry: entry,
            route_exit: exit,
            role: 1,
            steering: 0.06,
            ..CavReport::EMPTY
        })
        .unwrap();
        let valid = validate_frame(&f).unwrap();
        let mut o = Observation::ZERO;
        build(&valid, 0, &map, &mut o).unwrap();
        let close = |a: f32, b: f32| (a - b).abs() < 1e-4;
        assert!(close(o.values[0], 0.5), "speed {}", o.values[0]);
        assert!(close(o.values[4], 1.0) && close(o.values[3], 0.0));
        assert!(close(o.values[6], 0.0), "on the centre line");
        assert!(close(o.values[7], 0.1));
        assert!(
            close(o.values[8], 10.0 / 50.0),
            "10 m to the junction: {}",
            o.values[8]
        );
        assert!(o.values[9] > o.values[8]);
        assert!(close(o.values[11], 0.0), "straight route");
        // The standing car ahead is the leader: 10 m centre to centre, two half lengths less.
        assert_eq!(o.values[12], 1.0);
        assert!(close(o.values[13], (10.0 - 4.5) / 50.0), "{}", o.values[13]);
        assert!(close(o.values[14], -7.5 / 15.0), "{}", o.values[14]);
        let v0 = o.veh(0);
        assert_eq!(v0[0], 1.0);
        assert!(close(v0[1], 10.0 / 50.0) && close(v0[2], 0.0));
        assert!(close(v0[3], -7.5 / 15.0), "closing at ego speed");
        assert_eq!(v0[9], 0.0);
        assert_eq!(o.veh(1), &[0.0; VEH_DIM]);
        let p0 = o.ped(0);
        assert!(close(p0[1], 3.0 / 30.0) && close(p0[2], 1.0) && close(p0[3], 0.0));
        assert!(close(p0[4], 0.75));
        assert!(close(p0[5], 1.5 / 2.0), "walking straight at the ego");
        assert_eq!(o.role(), &[0.0, 1.0, 0.0]);
        assert!(close(o.ctx()[0], 1.0 / 8.0) && close(o.ctx()[1], 3.0 / 64.0));
        let m = o.mask();
        assert_eq!(m.iter().filter(|&&x| x).count(), 3);
        assert!(m[0] && m[1] && m[1 + K_VEH]);
        let t = o.tokens();
        assert_eq!(t.ego[CORE_DIM + 1], 1.0);
        assert_eq!(t.veh[0], <[f32; VEH_DIM]>::try_from(o.veh(0)).unwrap());
    }

    /// A car on route `(entry, exit)` of the synthetic junction, `before` m before its entry.
    fn on_route(
        map: &crate::geometry::RouteMap,
        id: u32,
        (entry, exit): (u8, u8),
        before: f32,
        speed: f32,
    ) -> (BevObject, f32) {
        let route = map.route(entry, exit).unwrap();
        let s = route.s_entry() - before;
        let (p, h) = route.point_at(s);
        let car = BevObject {
            id,
            class: ObjectClass::Car as u8,
            x: p[0],
            y: p[1],
            heading: h,
            vx: speed * h.cos(),
            vy: speed * h.sin(),
            length: 4.5,
            width: 1.8,
            quality: 1.0,
            ..BevObject::EMPTY
        };
        (car, s)
    }

    #[test]
    fn right_of_way_features_come_from_the_maps_conflict_table() {
        let map = synthetic::cross_map();
        let idx = |e, x| map.route_index(e, x).unwrap();
        // Ego: from the minor north arm (1) straight on, 10 m before the junction. A car on the
        // major east arm (0) going straight, 15 m before it at 10 m/s; a car behind the ego on its
        // own route; a car on the major west arm (2) that will turn right into the ego's exit.
        let (ego, s_e) = on_route(&map, 1, (1, 3), 10.0, 5.0);
        let (major, s_o) = on_route(&map, 2, (0, 2), 15.0, 10.0);
        let (behind, _) = on_route(&map, 3, (1, 3), 25.0, 5.0);
        let (merging, s_m) = on_route(&map, 4, (2, 3), 20.0, 4.0);
        let mut f = BevFrame::EMPTY;
        for o in [ego, major, behind, merging] {
            f.push_object(o).unwrap();
        }
        f.push_cav(CavReport {
            cav_id: 7,
            object_id: 1,
            route_entry: 1,
            route_exit: 3,
            role: Role::Straight as u8,
            ..CavReport::EMPTY
        })
        .unwrap();
        let valid = validate_frame(&f).unwrap();
        let mut o = Observation::ZERO;
        build(&valid, 0, &map, &mut o).unwrap();
        let slot = |id: u32| {
            (0..K_VEH)
                .map(|k| o.veh(k))
                .find(|v| {
                    let other = f.objects().iter().find(|b| b.id == id).unwrap();
                    let (dx, dy) = (other.x - ego.x, other.y - ego.y);
                    let (sn, cs) = ego.heading.sin_cos();
                    v[0] == 1.0 && (v[1] - (cs * dx + sn * dy) / 50.0).abs() < 1e-5
                })
                .unwrap()
                .to_vec()
        };
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
        let c = map.conflict(idx(1, 3), idx(0, 2)).unwrap();
        let m = slot(2);
        assert_eq!(
            &m[10..14],
            &[1.0, 1.0, 0.0, 0.0],
            "the ego gives way: {m:?}"
        );
        assert!(close(m[14], (c.a_span[0] - s_e) / 50.0), "{m:?}");
        assert!(close(m[15], (c.b_span[0] - s_o) / 50.0), "{m:?}");
        assert!(close(m[16], (c.b_span[0] - s_o) / 10.0 / 5.0), "{m:?}");
        // The same route: no conflict. Behind the ego, it is no leader; crossing, neither is
        // the major-road car.
        assert_eq!(&slot(3)[10..], &[0.0; 7]);
        assert_eq!(&o.values[12..15], &[0.0; 3]);
        // A car on the west arm's lane, before the junction, may go any of three ways: the
        // conflict it reaches first counts (here a crossing, not the merge of its right turn).
        let mm = slot(4);
        let first = [(2, 0), (2, 1), (2, 3)]
            .into_iter()
            .map(|r| {
                let c = map.conflict(idx(1, 3), idx(r.0, r.1)).unwrap();
                (c.b_span[0] - s_m, c)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        assert!(!first.1.merge && first.1.a_yields);
        assert_eq!(&mm[10..14], &[1.0, 1.0, 0.0, 0.0], "{mm:?}");
        assert!(close(mm[15], first.0 / 50.0), "{mm:?}");
        // Inside the junction on its right turn, only the merge is left.
        let mut g = f;
        let turn = map.route(2, 3).unwrap();
        let cm = map.conflict(idx(1, 3), idx(2, 3)).unwrap();
        let (p, h) = turn.point_at(cm.b_span[0] - 1.0);
        (g.objects[3].x, g.objects[3].y, g.objects[3].heading) = (p[0], p[1], h);
        assert!(cm.merge);
        let valid = validate_frame(&g).unwrap();
        let mut o3 = Observation::ZERO;
        build(&valid, 0, &map, &mut o3).unwrap();
        let k = (0..K_VEH)
            .find(|&k| (o3.veh(k)[15] - 1.0 / 50.0).abs() < 1e-4)
            .unwrap_or_else(|| {
                panic!(
                    "{:?}",
                    (0..K_VEH)
                        .map(|k| o3.veh(k)[10..].to_vec())
                        .collect::<Vec<_>>()
                )
            });
        assert_eq!(&o3.veh(k)[10..14], &[1.0, 1.0, 0.0, 1.0]);

        // Seen from the major-road car as a CAV: the ego now gives way to it.
        let mut g = f;
        g.push_cav(CavReport {
            cav_id: 8,
            object_id: 2,
            route_entry: 0,
            route_exit: 2,
            role: Role::Straight as u8,
            ..CavReport::EMPTY
        })
        .unwrap();
        let valid = validate_frame(&g).unwrap();
        let mut o2 = Observation::ZERO;
        build(&valid, 1, &map, &mut o2).unwrap();
        let k = (0..K_VEH).find(|&k| o2.veh(k)[9] == 1.0).unwrap();
        assert_eq!(&o2.veh(k)[10..14], &[1.0, 0.0, 1.0, 0.0]);

        // Once the major-road car is past the conflict, it no longer counts; turned away from its
        // route, it matches none.
        let mut past = f;
        past.object_count = 3; // without the car of the west arm
        let route = map.route(0, 2).unwrap();
        let (p, h) = route.point_at(c.b_span[1] + 1.0);
        (
            past.objects[1].x,
            past.objects[1].y,
            past.objects[1].heading,
        ) = (p[0], p[1], h);
        let mut turned = f;
        turned.object_count = 3;
        turned.objects[1].heading += 1.0;
        for g in [past, turned] {
            let valid = validate_frame(&g).unwrap();
            build(&valid, 0, &map, &mut o).unwrap();
            assert!(
                (0..K_VEH).all(|k| o.veh(k)[10..] == [0.0; 7]),
                "{:?}",
                o.veh(0)
            );
        }
        // A map without a conflict table gives zeros.
        struct NoTable(crate::geometry::RouteMap);
        impl JunctionGeometry for NoTable {
            fn centre(&self) -> [f32; 2] {
                self.0.centre()
            }
            fn radius(&self) -> f32 {
                self.0.radius()
            }
            fn approach_count(&self) -> u32 {
                self.0.approach_count()
            }
            fn contains(&self, p: [f32; 2]) -> bool {
                self.0.contains(p)
            }
            fn route(&self, e: u8, x: u8) -> Option<&crate::geometry::RoutePath> {
                self.0.route(e, x)
            }
        }
        let valid = validate_frame(&f).unwrap();
        build(&valid, 0, &NoTable(map.clone()), &mut o).unwrap();
        assert!((0..K_VEH).all(|k| o.veh(k)[10..] == [0.0; 7]));
    }

    #[test]
    fn every_observation_of_random_frames_is_finite_and_clipped() {
        let map = synthetic::cross_map();
        for seed in 0..200 {
            let f = synthetic::busy_frame(seed, 8, 64, &map);
            let valid = validate_frame(&f).unwrap();
            for c in 0..8 {
                let mut o = Observation::ZERO;
                build(&valid, c, &map, &mut o).unwrap();
                assert!(o.values.iter().all(|v| v.is_finite() && v.abs() <= CLIP));
                assert_eq!(o.role().iter().sum::<f32>(), 1.0);
            }
        }
    }

    fn good() -> (crate::geometry::RouteMap, BevFrame) {
        let map = synthetic::cross_map();
        let f = synthetic::busy_frame(3, 3, 20, &map);
        (map, f)
    }

    #[test]
    fn bad_frames_give_frame_level_errors() {
        let (_, f) = good();
        let mut g = f;
        g.object_count = 65;
        assert_eq!(
            validate_frame(&g).unwrap_err(),
            ObsError::TooManyObjects { count: 65 }
        );
        let mut g = f;
        g.cav_count = 9;
        assert_eq!(
            validate_frame(&g).unwrap_err(),
            ObsError::TooManyCavs { count: 9 }
        );
        for (field, poke) in [
            (
                ObjectField::Position,
                (|o: &mut BevObject| o.y = f32::NAN) as fn(&mut BevObject),
            ),
            (ObjectField::Heading, |o| o.heading = f32::INFINITY),
            (ObjectField::Velocity, |o| o.vx = f32::NAN),
            (ObjectField::Extent, |o| o.width = f32::NEG_INFINITY),
            (ObjectField::PosStd, |o| o.pos_std = f32::NAN),
            (ObjectField::Quality, |o| o.quality = f32::NAN),
        ] {
            let mut g = f;
            poke(&mut g.objects[5]);
            assert_eq!(
                validate_frame(&g).unwrap_err(),
                ObsError::NonFinite { object: 5, field }
            );
        }
        for (field, poke) in [
            (
                ObjectField::Position,
                (|o: &mut BevObject| o.x = 2.0e5) as fn(&mut BevObject),
            ),
            (ObjectField::Heading, |o| o.heading = 100.0),
            (ObjectField::Velocity, |o| o.vy = 90.0),
            (ObjectField::Extent, |o| o.length = 0.0),
            (ObjectField::Extent, |o| o.width = 7.0),
            (ObjectField::PosStd, |o| o.pos_std = -1.0),
            (ObjectField::Quality, |o| o.quality = 1.5),
        ] {
            let mut g = f;
            poke(&mut g.objects[2]);
            assert_eq!(
                validate_frame(&g).unwrap_err(),
                ObsError::OutOfRange { object: 2, field }
            );
        }
        let mut g = f;
        g.objects[4].class = 9;
        assert_eq!(
            validate_frame(&g).unwrap_err(),
            ObsError::UnknownClass { object: 4, code: 9 }
        );
        let mut g = f;
        g.objects[7].id = g.objects[3].id;
        assert_eq!(
            validate_frame(&g).unwrap_err(),
            ObsError::DuplicateObjectId {
                id: g.objects[3].id
            }
        );
        let mut g = f;
        g.cavs[2].cav_id = g.cavs[0].cav_id;
        assert_eq!(
            validate_frame(&g).unwrap_err(),
            ObsError::DuplicateCavId {
                cav_id: g.cavs[0].cav_id
            }
        );
        assert!(ObsError::TooManyCavs { count: 9 }.cav_id().is_none());
    }

    #[test]
    fn bad_cav_reports_give_errors_naming_the_cav() {
        let (map, f) = good();
        let check = |g: &BevFrame, want: ObsError| {
            let valid = validate_frame(g).unwrap();
            let mut o = Observation::ZERO;
            o.values[0] = 9.0;
            assert_eq!(build(&valid, 1, &map, &mut o).unwrap_err(), want);
            assert_eq!(o, Observation::ZERO, "output left zeroed");
            assert_eq!(want.cav_id(), Some(g.cavs[1].cav_id));
            // The other CAVs are still observable.
            assert!(build(&valid, 0, &map, &mut o).is_ok());
        };
        let id = f.cavs[1].cav_id;
        let mut g = f;
        g.cavs[1].object_id = 4242;
        check(
            &g,
            ObsError::CavObjectMissing {
                cav_id: id,
                object_id: 4242,
            },
        );
        let mut g = f;
        g.cavs[1].role = 3;
        check(
            &g,
            ObsError::BadRole {
                cav_id: id,
                code: 3,
            },
        );
        let mut g = f;
        g.cavs[1].steering = f32::NAN;
        check(&g, ObsError::BadSteering { cav_id: id });
        let mut g = f;
        g.cavs[1].steering = 1.5;
        check(&g, ObsError::BadSteering { cav_id: id });
        let mut g = f;
        g.cavs[1].route_exit = 77;
        check(
            &g,
            ObsError::UnknownRoute {
                cav_id: id,
                entry: g.cavs[1].route_entry,
                exit: 77,
            },
        );
        let mut g = f;
        let ego = g
            .objects()
            .iter()
            .position(|o| o.id == g.cavs[1].object_id)
            .unwrap();
        g.objects[ego].class = ObjectClass::Pedestrian as u8;
        check(&g, ObsError::CavIsPedestrian { cav_id: id });
        let valid = validate_frame(&f).unwrap();
        let mut o = Observation::ZERO;
        assert_eq!(
            build(&valid, 3, &map, &mut o).unwrap_err(),
            ObsError::NoSuchCav { index: 3 }
        );
    }
}
