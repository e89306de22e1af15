//! One tick of the RSU's decision core: a BEV frame in, a command for every CAV out.
//!
//! [`Controller::process`] validates the frame, builds each CAV's observation ([`crate::obs`]),
//! runs the role policy of each CAV's role batched over the CAVs that share it
//! ([`crate::policy`]), passes the commands through the safety filter ([`crate::safety`], on by
//! default) and fills the [`CommandFrame`]. It allocates nothing. The deadline monitor wraps
//! around it in the RSU service ([`crate::service`]).
//!
//! Bad input never stops the tick: a frame that fails validation gets the fallback command for
//! every CAV it reports, a CAV whose own report is bad gets it alone (both flagged
//! [`flags::INVALID_INPUT`]); the other CAVs are served normally.

use weights::Role;

use crate::geometry::JunctionGeometry;
use crate::obs::{self, ObsError, Observation};
use crate::policy::{Action, Policy, PolicyError};
use crate::safety::{SafetyConfig, SafetyError, SafetyFilter, SafetyOutcome};
use crate::wire::{flags, BevFrame, CavCommand, CommandFrame, MAX_CAVS};

/// The fallback acceleration: a comfortable deceleration, m/s². The steering rate is held at 0.
pub const FALLBACK_ACCEL: f32 = -2.5;

/// What one tick did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TickSummary {
    /// CAVs that got the policy's command.
    pub served: u8,
    /// CAVs that got the fallback command.
    pub fallbacks: u8,
    /// The frame-level error, if the whole frame was refused.
    pub frame_error: Option<ObsError>,
    /// The first CAV-level error of the tick, if any.
    pub cav_error: Option<ObsError>,
    /// A policy error, if a role's network failed (its CAVs got the fallback).
    pub policy_error: Option<PolicyError>,
    /// What the safety filter did.
    pub safety: SafetyOutcome,
}

/// The decision core: the junction's geometry and one policy per role, with every buffer it needs.
pub struct Controller<G: JunctionGeometry> {
    map: G,
    policies: [Policy; 3],
    obs: [[Observation; MAX_CAVS]; 3],
    members: [[u8; MAX_CAVS]; 3],
    actions: [Action; MAX_CAVS],
    safety: SafetyFilter,
}

impl<G: JunctionGeometry> Controller<G> {
    /// A controller for a junction, with the left, straight and right policies in that order,
    /// and the safety filter on with its default settings.
    pub fn new(map: G, policies: [Policy; 3]) -> Result<Self, PolicyError> {
        for (p, role) in policies.iter().zip(Role::ALL) {
            if p.role() != role {
                return Err(PolicyError::RoleMismatch {
                    expected: role,
                    found: p.role(),
                });
            }
        }
        Ok(Controller {
            map,
            policies,
            obs: [[Observation::ZERO; MAX_CAVS]; 3],
            members: [[0; MAX_CAVS]; 3],
            actions: [Action::default(); MAX_CAVS],
            safety: SafetyFilter::new(SafetyConfig::default())
                .expect("the default safety settings are valid"),
        })
    }

    /// The same controller with other safety filter settings (`enabled: false` switches it off).
    pub fn with_safety(mut self, cfg: SafetyConfig) -> Result<Self, SafetyError> {
        self.safety = SafetyFilter::new(cfg)?;
        Ok(self)
    }

    /// The safety filter's settings.
    pub fn safety(&self) -> &SafetyConfig {
        self.safety.config()
    }

    /// The junction geometry.
    pub fn map(&self) -> &G {
        &self.map
    }

    /// The policy of a role.
    pub fn policy(&self, role: Role) -> &Policy {
        &self.policies[role as usize]
    }

    /// Answers one frame into `out`: one command per CAV report, in the report order.
    pub fn process(&mut self, frame: &BevFrame, out: &mut CommandFrame) -> TickSummary {
        let mut summary = TickSummary::default();
        let cavs = frame.cavs();
        out.seq = frame.seq;
        out.stamp_ns = frame.stamp_ns;
        out.flags = 0;
        out.cav_count = cavs.len() as u32;
        for (cmd, report) in out.commands.iter_mut().zip(cavs) {
            *cmd = fallback(report.cav_id, flags::INVALID_INPUT);
        }
        let valid = match obs::validate_frame(frame) {
            Ok(v) => v,
            Err(e) => {
                out.flags = flags::INVALID_INPUT | flags::FALLBACK;
                summary.fallbacks = cavs.len() as u8;
                summary.frame_error = Some(e);
                return summary;
            }
        };
        let mut counts = [0usize; 3];
        for (c, report) in cavs.iter().enumerate() {
            let Some(role) = report.role() else {
                summary.cav_error.get_or_insert(ObsError::BadRole {
                    cav_id: report.cav_id,
                    code: report.role,
                });
                summary.fallbacks += 1;
                continue;
            };
            let r = role as usize;
            match obs::build(&valid, c, &self.map, &mut self.obs[r][counts[r]]) {
                Ok(()) => {
                    self.members[r][counts[r]] = c as u8;
                    counts[r] += 1;
                }
                Err(e) => {
                    summary.cav_error.get_or_insert(e);
                    summary.fallbacks += 1;
                }
            }
        }
        for (r, &n) in counts.iter().enumerate() {
            if n == 0 {
                continue;
            }
            match self.policies[r].forward(&self.obs[r][..n], &mut self.actions[..n]) {
                Ok(()) => {
                    for (&c, a) in self.members[r][..n].iter().zip(&self.actions[..n]) {
                        let cmd = &mut out.commands[c as usize];
                        cmd.flags = 0;
                        cmd.accel = a.accel;
                        cmd.steer_rate = a.steer_rate;
                    }
                    summary.served += n as u8;
                }
                Err(e) => {
                    for &c in &self.members[r][..n] {
                        out.commands[c as usize].flags = flags::FALLBACK;
                    }
                    summary.policy_error.get_or_insert(e);
                    summary.fallbacks += n as u8;
                }
            }
        }
        summary.safety = self.safety.apply(frame, &self.map, out);
        summary
    }
}

/// The documented fallback command for a CAV: comfortable braking, steering held.
pub fn fallback(cav_id: u32, extra_flags: u32) -> CavCommand {
    CavCommand {
        cav_id,
        flags: flags::FALLBACK | extra_flags,
        accel: FALLBACK_ACCEL,
        steer_rate: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{random_weights, Architecture};
    use crate::synthetic;

    /// Safety filter off, so commands are exactly the policies' outputs.
    fn controller() -> Controller<crate::geometry::RouteMap> {
        let arch = Architecture::default();
        let p = Role::ALL.map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
        Controller::new(synthetic::cross_map(), p)
            .unwrap()
            .with_safety(SafetyConfig {
                enabled: false,
                ..SafetyConfig::default()
            })
            .unwrap()
    }

    #[test]
    fn every_cav_is_answered_in_report_order_by_its_role_policy() {
        let mut c = controller();
        let frame = synthetic::busy_frame(42, 8, 40, c.map());
        let mut out = CommandFrame::EMPTY;
        let s = c.process(&frame, &mut out);
        assert_eq!((s.served, s.fallbacks), (8, 0));
        assert_eq!((out.seq, out.cav_count), (frame.seq, 8));
        let roles: std::collections::HashSet<u8> = frame.cavs().iter().map(|r| r.role).collect();
        assert!(roles.len() >= 2, "the seed mixes roles");
        for (cmd, report) in out.commands().iter().zip(frame.cavs()) {
            assert_eq!(cmd.cav_id, report.cav_id);
            assert_eq!(cmd.flags, 0);
            // The same CAV's observation through its own role's policy gives the same command.
            let mut o = Observation::ZERO;
            let i = frame
                .cavs()
                .iter()
                .position(|r| r.cav_id == report.cav_id)
                .unwrap();
            obs::build(&obs::validate_frame(&frame).unwrap(), i, c.map(), &mut o).unwrap();
            let role = report.role().unwrap();
            let mut a = [Action::default()];
            c.policies[role as usize].forward(&[o], &mut a).unwrap();
            assert!((a[0].accel - cmd.accel).abs() < 1e-6);
        }
    }

    #[test]
    fn a_bad_frame_gets_fallbacks_for_all_and_a_bad_report_for_one() {
        let mut c = controller();
        let good = synthetic::busy_frame(7, 3, 30, c.map());
        let mut out = CommandFrame::EMPTY;
        let mut bad = good;
        bad.objects[4].x = f32::NAN;
        let s = c.process(&bad, &mut out);
        assert!(matches!(
            s.frame_error,
            Some(ObsError::NonFinite { object: 4, .. })
        ));
        assert_eq!((s.served, s.fallbacks, out.cav_count), (0, 3, 3));
        assert!(out
            .commands()
            .iter()
            .all(|m| m.flags & flags::FALLBACK != 0 && m.accel == FALLBACK_ACCEL));
        let mut one = good;
        one.cavs[1].route_exit = 99;
        let s = c.process(&one, &mut out);
        assert_eq!((s.served, s.fallbacks), (2, 1));
        assert_eq!(
            out.commands[1].flags,
            flags::FALLBACK | flags::INVALID_INPUT
        );
        assert_eq!(out.commands[0].flags, 0);
        assert!(matches!(s.cav_error, Some(ObsError::UnknownRoute { .. })));
        let mut role = good;
        role.cavs[2].role = 7;
        let s = c.process(&role, &mut out);
        assert_eq!((s.served, s.fallbacks), (2, 1));
    }

    #[test]
    fn policies_must_sit_in_their_role_slots() {
        let arch = Architecture::default();
        let p = [Role::Straight, Role::Left, Role::Right]
            .map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
        assert!(matches!(
            Controller::new(synthetic::cross_map(), p),
            Err(PolicyError::RoleMismatch {
                expected: Role::Left,
                found: Role::Straight
            })
        ));
    }
}
