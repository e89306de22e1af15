//! Wire types: the frames that cross process boundaries (iceoryx2 shared memory).
//!
//! [`BevFrame`] goes from the perception side (hil_sim in SIL) to the RSU; [`CommandFrame`] goes
//! back. Both are `#[repr(C)]`, `Copy`, fixed-size, have no implicit padding (every gap is an
//! explicit `reserved` field, written as zero) and carry an explicit iceoryx2 type name with a
//! version, so two processes built from different commits refuse to talk instead of misreading.
//!
//! Conventions: map frame in metres, x east, y north (SUMO's); headings in radians,
//! counter-clockwise from +x; time stamps in nanoseconds.
//!
//! Enumerations are stored as raw integers (`class`, `role`), never as Rust enums, because another
//! process can write any byte; [`BevObject::class`] and [`CavReport::role`] decode them.

use iceoryx2::prelude::ZeroCopySend;

/// Most perceived objects one BEV frame carries.
pub const MAX_OBJECTS: usize = 64;
/// Most CAVs one RSU serves in a frame.
pub const MAX_CAVS: usize = 8;

/// What a perceived object is. Codes as in [`BevObject::class`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum ObjectClass {
    /// Detected, class unknown: treated as a vehicle-sized obstacle.
    Unknown = 0,
    /// Passenger car or van.
    Car = 1,
    /// Truck or bus.
    TruckBus = 2,
    /// Bicycle with rider.
    Bicycle = 3,
    /// Pedestrian.
    Pedestrian = 4,
}

impl ObjectClass {
    /// The class for a wire code, if it is one.
    pub fn from_code(code: u8) -> Option<ObjectClass> {
        match code {
            0 => Some(ObjectClass::Unknown),
            1 => Some(ObjectClass::Car),
            2 => Some(ObjectClass::TruckBus),
            3 => Some(ObjectClass::Bicycle),
            4 => Some(ObjectClass::Pedestrian),
            _ => None,
        }
    }
}

/// One road user as the RSU's bird's-eye view perceives it.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct BevObject {
    /// Track id, unique within a frame.
    pub id: u32,
    /// [`ObjectClass`] code.
    pub class: u8,
    /// Zero.
    pub reserved: [u8; 3],
    /// Position of the box centre, m.
    pub x: f32,
    /// Position of the box centre, m.
    pub y: f32,
    /// Heading, rad, counter-clockwise from +x.
    pub heading: f32,
    /// Velocity, m/s.
    pub vx: f32,
    /// Velocity, m/s.
    pub vy: f32,
    /// Box length along the heading, m.
    pub length: f32,
    /// Box width, m.
    pub width: f32,
    /// One standard deviation of the position estimate, m (≥ 0).
    pub pos_std: f32,
    /// Detection quality score in `[0, 1]`.
    pub quality: f32,
}

impl BevObject {
    /// An all-zero object (for padding the unused slots of a frame).
    pub const EMPTY: BevObject = BevObject {
        id: 0,
        class: 0,
        reserved: [0; 3],
        x: 0.0,
        y: 0.0,
        heading: 0.0,
        vx: 0.0,
        vy: 0.0,
        length: 0.0,
        width: 0.0,
        pos_std: 0.0,
        quality: 0.0,
    };

    /// The decoded class, `None` for an unknown code.
    pub fn class(&self) -> Option<ObjectClass> {
        ObjectClass::from_code(self.class)
    }

    /// Speed, m/s.
    pub fn speed(&self) -> f32 {
        (self.vx * self.vx + self.vy * self.vy).sqrt()
    }
}

/// What a CAV reports about itself over V2I (uplink).
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CavReport {
    /// The CAV's id (its V2I identity).
    pub cav_id: u32,
    /// The id of the BEV object that is this CAV.
    pub object_id: u32,
    /// Approach the CAV's route enters the junction from.
    pub route_entry: u8,
    /// Approach the route leaves by.
    pub route_exit: u8,
    /// Role code: 0 left, 1 straight, 2 right (as [`weights::Role`]).
    pub role: u8,
    /// Zero.
    pub reserved: u8,
    /// Front-wheel steering angle, rad (positive turns left).
    pub steering: f32,
}

impl CavReport {
    /// An all-zero report (for padding).
    pub const EMPTY: CavReport = CavReport {
        cav_id: 0,
        object_id: 0,
        route_entry: 0,
        route_exit: 0,
        role: 0,
        reserved: 0,
        steering: 0.0,
    };

    /// The decoded role, `None` for an unknown code.
    pub fn role(&self) -> Option<weights::Role> {
        weights::Role::from_code(u32::from(self.role))
    }
}

/// One bird's-eye-view frame of the junction, with the CAVs' self-reports.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("rsu::BevFrame/v1")]
#[repr(C)]
pub struct BevFrame {
    /// Sequence number, +1 per frame.
    pub seq: u64,
    /// Sensor time stamp, ns.
    pub stamp_ns: u64,
    /// Which map (junction) this frame is of.
    pub map_id: u32,
    /// Objects in use in `objects`.
    pub object_count: u32,
    /// Reports in use in `cavs`.
    pub cav_count: u32,
    /// Zero.
    pub reserved: u32,
    /// The perceived objects; entries past `object_count` are ignored.
    pub objects: [BevObject; MAX_OBJECTS],
    /// The CAV self-reports; entries past `cav_count` are ignored.
    pub cavs: [CavReport; MAX_CAVS],
}

impl BevFrame {
    /// A frame with no objects and no CAVs.
    pub const EMPTY: BevFrame = BevFrame {
        seq: 0,
        stamp_ns: 0,
        map_id: 0,
        object_count: 0,
        cav_count: 0,
        reserved: 0,
        objects: [BevObject::EMPTY; MAX_OBJECTS],
        cavs: [CavReport::EMPTY; MAX_CAVS],
    };

    /// The objects in use (at most [`MAX_OBJECTS`], whatever `object_count` says).
    pub fn objects(&self) -> &[BevObject] {
        &self.objects[..(self.object_count as usize).min(MAX_OBJECTS)]
    }

    /// The CAV reports in use (at most [`MAX_CAVS`], whatever `cav_count` says).
    pub fn cavs(&self) -> &[CavReport] {
        &self.cavs[..(self.cav_count as usize).min(MAX_CAVS)]
    }

    /// Appends an object. Gives it back if the frame is full.
    pub fn push_object(&mut self, object: BevObject) -> Result<(), BevObject> {
        let n = self.object_count as usize;
        if n >= MAX_OBJECTS {
            return Err(object);
        }
        self.objects[n] = object;
        self.object_count += 1;
        Ok(())
    }

    /// Appends a CAV report. Gives it back if the frame is full.
    pub fn push_cav(&mut self, report: CavReport) -> Result<(), CavReport> {
        let n = self.cav_count as usize;
        if n >= MAX_CAVS {
            return Err(report);
        }
        self.cavs[n] = report;
        self.cav_count += 1;
        Ok(())
    }
}

/// Bits of [`CavCommand::flags`] (and of [`CommandFrame::flags`] for the whole frame).
pub mod flags {
    /// The command is the documented fallback (comfortable braking, steering held), not the
    /// policy's.
    pub const FALLBACK: u32 = 1 << 0;
    /// The safety filter replaced the command (the policy's, or a fallback's gentler braking) by
    /// harder braking.
    pub const SAFETY_OVERRIDE: u32 = 1 << 1;
    /// The input was stale (no fresh frame within the allowed time).
    pub const STALE_INPUT: u32 = 1 << 2;
    /// The tick would have answered after its deadline.
    pub const DEADLINE_MISS: u32 = 1 << 3;
    /// The frame (or this CAV's part of it) failed validation.
    pub const INVALID_INPUT: u32 = 1 << 4;
}

/// The command for one CAV (downlink): the paper's action (eq. 2).
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CavCommand {
    /// The CAV this command is for.
    pub cav_id: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// Longitudinal acceleration, m/s² (negative brakes).
    pub accel: f32,
    /// Steering angular velocity, rad/s (positive turns left).
    pub steer_rate: f32,
}

impl CavCommand {
    /// An all-zero command (for padding).
    pub const EMPTY: CavCommand = CavCommand {
        cav_id: 0,
        flags: 0,
        accel: 0.0,
        steer_rate: 0.0,
    };
}

/// The RSU's answer to one [`BevFrame`].
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("rsu::CommandFrame/v1")]
#[repr(C)]
pub struct CommandFrame {
    /// The sequence number of the frame this answers.
    pub seq: u64,
    /// That frame's time stamp, ns (echoed, for round-trip measurement).
    pub stamp_ns: u64,
    /// Commands in use in `commands`.
    pub cav_count: u32,
    /// [`flags`] bits that apply to the whole frame.
    pub flags: u32,
    /// One command per CAV, in the order of the frame's reports.
    pub commands: [CavCommand; MAX_CAVS],
}

impl CommandFrame {
    /// A frame with no commands.
    pub const EMPTY: CommandFrame = CommandFrame {
        seq: 0,
        stamp_ns: 0,
        cav_count: 0,
        flags: 0,
        commands: [CavCommand::EMPTY; MAX_CAVS],
    };

    /// The commands in use.
    pub fn commands(&self) -> &[CavCommand] {
        &self.commands[..(self.cav_count as usize).min(MAX_CAVS)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, size_of};

    #[test]
    fn sizes_and_alignments_are_pinned() {
        // Changing any of these changes the wire format: bump the type names' version too.
        assert_eq!(size_of::<BevObject>(), 44);
        assert_eq!(align_of::<BevObject>(), 4);
        assert_eq!(size_of::<CavReport>(), 16);
        assert_eq!(align_of::<CavReport>(), 4);
        assert_eq!(size_of::<BevFrame>(), 32 + 44 * MAX_OBJECTS + 16 * MAX_CAVS);
        assert_eq!(size_of::<BevFrame>(), 2976);
        assert_eq!(align_of::<BevFrame>(), 8);
        assert_eq!(size_of::<CavCommand>(), 16);
        assert_eq!(size_of::<CommandFrame>(), 24 + 16 * MAX_CAVS);
        assert_eq!(align_of::<CommandFrame>(), 8);
    }

    #[test]
    fn field_offsets_have_no_hidden_padding() {
        assert_eq!(core::mem::offset_of!(BevObject, x), 8);
        assert_eq!(core::mem::offset_of!(BevObject, quality), 40);
        assert_eq!(core::mem::offset_of!(BevFrame, objects), 32);
        assert_eq!(core::mem::offset_of!(BevFrame, cavs), 32 + 44 * MAX_OBJECTS);
        assert_eq!(core::mem::offset_of!(CommandFrame, commands), 24);
    }

    #[test]
    fn type_names_are_explicit_and_versioned() {
        // SAFETY: `type_name` is unsafe only because implementing the trait is; calling it reads a
        // constant string.
        let (bev, cmd) = unsafe {
            (
                <BevFrame as ZeroCopySend>::type_name(),
                <CommandFrame as ZeroCopySend>::type_name(),
            )
        };
        assert_eq!(bev, "rsu::BevFrame/v1");
        assert_eq!(cmd, "rsu::CommandFrame/v1");
    }

    #[test]
    fn push_fails_when_full_instead_of_growing() {
        let mut f = BevFrame::EMPTY;
        for i in 0..MAX_OBJECTS as u32 {
            let o = BevObject {
                id: i,
                ..BevObject::EMPTY
            };
            assert!(f.push_object(o).is_ok());
        }
        let extra = BevObject {
            id: 999,
            ..BevObject::EMPTY
        };
        assert_eq!(f.push_object(extra), Err(extra));
        assert_eq!(f.objects().len(), MAX_OBJECTS);
        for i in 0..MAX_CAVS as u32 {
            assert!(f
                .push_cav(CavReport {
                    cav_id: i,
                    ..CavReport::EMPTY
                })
                .is_ok());
        }
        assert!(f.push_cav(CavReport::EMPTY).is_err());
        // A corrupted count never reads out of bounds.
        f.object_count = 1_000;
        f.cav_count = u32::MAX;
        assert_eq!(f.objects().len(), MAX_OBJECTS);
        assert_eq!(f.cavs().len(), MAX_CAVS);
        assert_eq!(ObjectClass::from_code(5), None);
        assert_eq!(ObjectClass::from_code(4), Some(ObjectClass::Pedestrian));
    }
}
