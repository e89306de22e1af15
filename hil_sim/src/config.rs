//! Every tunable of the plant in one place, with documented defaults. A configuration file is
//! JSON with any subset of these fields (`hil-sim … --config FILE`); unknown fields and
//! out-of-range values are refused with a message naming the field.

use serde::{Deserialize, Serialize};

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Simulation step, s. The RSU runs at 10 Hz, so 0.1.
    pub dt: f64,
    /// Background traffic.
    pub traffic: TrafficConfig,
    /// Pedestrians.
    pub pedestrians: PedestrianConfig,
    /// The RSU's bird's-eye view.
    pub bev: BevConfig,
    /// Each vehicle's own sensors.
    pub onboard: OnboardConfig,
    /// The V2I channel.
    pub v2i: V2iConfig,
    /// Episode generation.
    pub scenario: ScenarioConfig,
    /// Reward weights.
    pub reward: crate::reward::RewardWeights,
}

/// Background (human-driven) traffic.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// Arrivals per hour on each major-road approach (Poisson).
    pub major_rate_vph: f64,
    /// Arrivals per hour on each minor-road approach (Poisson).
    pub minor_rate_vph: f64,
    /// Share of drivers who do not yield where they should.
    pub non_yield_fraction: f64,
    /// Share of trucks among background vehicles.
    pub truck_fraction: f64,
    /// Base critical gaps of gap acceptance by movement, s: `[left from the minor road, straight
    /// across the major road, right onto it, left from the major road]` (defaults: the Highway
    /// Capacity Manual's base values for two-way-stop control, 7.1 / 6.5 / 6.2 / 4.1 s).
    pub critical_gaps_s: [f64; 4],
    /// Each driver's gaps are the base times a factor drawn normal around 1 with this standard
    /// deviation (clipped to 0.6–1.5).
    pub critical_gap_sd: f64,
    /// Reaction time range across drivers `[lo, hi]`, s.
    pub reaction_time_s: [f64; 2],
    /// Desired speed as a factor of the speed limit, range across drivers.
    pub speed_factor: [f64; 2],
    /// Shares of left / straight / right among the movements a driver picks.
    pub turn_shares: [f64; 3],
    /// Seconds of traffic simulated before the CAVs appear, so the junction is not empty.
    pub warmup_s: f64,
}

/// Pedestrians.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PedestrianConfig {
    /// Arrivals per crosswalk per hour (Poisson).
    pub rate_per_crosswalk_ph: f64,
    /// Share who step out without looking.
    pub careless_fraction: f64,
    /// Walking speed range, m/s.
    pub speed_mps: [f64; 2],
}

/// The RSU's LiDAR bird's-eye view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevConfig {
    /// Range from the junction centre, m.
    pub range_m: f64,
    /// Probability that a road user is detected in a frame (CAVs are always in the frame: their
    /// V2I self-report is fused with the detection).
    pub detection_prob: f64,
    /// Position noise, standard deviation, m.
    pub pos_noise_m: f64,
    /// Heading noise, standard deviation, rad.
    pub heading_noise_rad: f64,
    /// Velocity noise, standard deviation per axis, m/s.
    pub vel_noise_mps: f64,
    /// Mean number of false detections per frame.
    pub false_positives_per_frame: f64,
}

/// Onboard sensing of one vehicle (what a non-cooperative car sees).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnboardConfig {
    /// Range, m.
    pub range_m: f64,
    /// Horizontal field of view centred on the heading, degrees (360 = all around).
    pub fov_deg: f64,
}

/// Uplink and downlink of the V2I channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct V2iConfig {
    /// Uplink (CAV reports) latency, ms; rounded up to whole steps.
    pub uplink_latency_ms: f64,
    /// Downlink (commands) latency, ms; rounded up to whole steps.
    pub downlink_latency_ms: f64,
    /// Probability that a message is lost.
    pub loss: f64,
    /// A CAV that has had no command for this long brakes to a stop, ms.
    pub watchdog_ms: f64,
    /// Deceleration of the watchdog stop, m/s².
    pub watchdog_brake_mps2: f64,
}

/// Episode generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// Share of episodes in which a background vehicle is timed to reach one CAV's conflict zone
    /// within ±`conflict_window_s` of the CAV's free-flow arrival.
    pub conflict_share: f64,
    /// Half-width of that arrival window, s.
    pub conflict_window_s: f64,
    /// Where CAVs appear: distance before the junction entry, range, m.
    pub cav_spawn_distance_m: [f64; 2],
    /// CAV initial speed range, m/s.
    pub cav_speed_mps: [f64; 2],
    /// Spread of CAV appearance times after warm-up, s.
    pub cav_stagger_s: f64,
    /// Length of the control zone before the junction entry, m: travel time runs from entering it
    /// to leaving the junction area.
    pub control_zone_m: f64,
    /// A CAV still in the junction or before it this long after it appeared is a timeout, s.
    pub timeout_s: f64,
    /// A CAV farther than this from its route's centre line has left the road, m.
    pub off_road_m: f64,
    /// Probability that an approach has cars parked on its shoulder (they hide crossing traffic
    /// from a car's own sensors, as in CARLA's towns).
    pub parked_share: f64,
    /// Most parked cars on one approach.
    pub parked_max: u32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            dt: 0.1,
            traffic: TrafficConfig::default(),
            pedestrians: PedestrianConfig::default(),
            bev: BevConfig::default(),
            onboard: OnboardConfig::default(),
            v2i: V2iConfig::default(),
            scenario: ScenarioConfig::default(),
            reward: crate::reward::RewardWeights::default(),
        }
    }
}

impl Default for TrafficConfig {
    fn default() -> Self {
        TrafficConfig {
            major_rate_vph: 200.0,
            minor_rate_vph: 100.0,
            non_yield_fraction: 0.03,
            truck_fraction: 0.08,
            critical_gaps_s: [7.1, 6.5, 6.2, 4.1],
            critical_gap_sd: 0.12,
            reaction_time_s: [0.6, 1.4],
            speed_factor: [0.85, 1.15],
            turn_shares: [0.25, 0.5, 0.25],
            warmup_s: 15.0,
        }
    }
}

impl Default for PedestrianConfig {
    fn default() -> Self {
        PedestrianConfig {
            rate_per_crosswalk_ph: 40.0,
            careless_fraction: 0.1,
            speed_mps: [1.0, 1.7],
        }
    }
}

impl Default for BevConfig {
    fn default() -> Self {
        BevConfig {
            range_m: 90.0,
            detection_prob: 0.98,
            pos_noise_m: 0.1,
            heading_noise_rad: 0.02,
            vel_noise_mps: 0.2,
            false_positives_per_frame: 0.05,
        }
    }
}

impl Default for OnboardConfig {
    fn default() -> Self {
        OnboardConfig {
            range_m: 80.0,
            fov_deg: 360.0,
        }
    }
}

impl Default for V2iConfig {
    fn default() -> Self {
        V2iConfig {
            uplink_latency_ms: 50.0,
            downlink_latency_ms: 50.0,
            loss: 0.01,
            watchdog_ms: 500.0,
            watchdog_brake_mps2: 4.0,
        }
    }
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig {
            conflict_share: 0.7,
            conflict_window_s: 2.0,
            cav_spawn_distance_m: [50.0, 70.0],
            cav_speed_mps: [7.0, 11.0],
            cav_stagger_s: 3.0,
            control_zone_m: 40.0,
            timeout_s: 90.0,
            off_road_m: 3.0,
            parked_share: 0.5,
            parked_max: 3,
        }
    }
}

/// A configuration value that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// What failed (in the message, not a `source`, so that it is printed once).
        error: std::io::Error,
    },
    /// Not valid JSON, an unknown field, or a value of the wrong type.
    // The JSON error is in the message, not a `source`: printed with its chain, it would
    // appear twice.
    #[error("config {path}: {}{error}", if field.is_empty() || field == "." { String::new() } else { format!("field {field}: ") })]
    Parse {
        /// The file.
        path: String,
        /// The field where parsing stopped, dotted (empty or `.` at the top level).
        field: String,
        /// What failed.
        error: serde_json::Error,
    },
    /// The JSON is not an object (an array would set fields by position).
    #[error("config {path}: a JSON object of fields is needed, not {found}")]
    NotAnObject {
        /// The file.
        path: String,
        /// What the text starts with instead.
        found: &'static str,
    },
    /// A value is out of its range.
    #[error("config field {field} = {value}: {rule}")]
    OutOfRange {
        /// The field, dotted.
        field: &'static str,
        /// Its value.
        value: String,
        /// The rule it breaks.
        rule: &'static str,
    },
}

impl SimConfig {
    /// Reads a JSON configuration file (fields not given keep their defaults) and checks it.
    pub fn from_file(path: &std::path::Path) -> Result<SimConfig, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Io {
            path: p.clone(),
            error,
        })?;
        SimConfig::from_json(&text).map_err(|e| match e {
            ConfigError::Parse { error, field, .. } => ConfigError::Parse {
                path: p,
                field,
                error,
            },
            ConfigError::NotAnObject { found, .. } => ConfigError::NotAnObject { path: p, found },
            other => other,
        })
    }

    /// Parses and checks a JSON configuration.
    pub fn from_json(text: &str) -> Result<SimConfig, ConfigError> {
        // An array would set the fields by position; other non-objects serde refuses itself.
        if text.trim_start().starts_with('[') {
            return Err(ConfigError::NotAnObject {
                path: "<json>".into(),
                found: "an array",
            });
        }
        let mut de = serde_json::Deserializer::from_str(text);
        let parse = |field: String, error| ConfigError::Parse {
            path: "<json>".into(),
            field,
            error,
        };
        let cfg: SimConfig = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            // The dotted path, without the segments the parser could not name (`?`).
            let field = e.path().to_string();
            let field = field
                .split('.')
                .filter(|p| *p != "?" && !p.is_empty())
                .collect::<Vec<_>>()
                .join(".");
            parse(field, e.into_inner())
        })?;
        de.end().map_err(|e| parse(String::new(), e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The same configuration with the scene's moving road users scaled by `factor`: the
    /// background traffic's arrival rates, the pedestrians' and the share of episodes with a
    /// timed conflict (0: an empty junction, parked cars aside; 1: unchanged).
    pub fn with_traffic_scaled(&self, factor: f64) -> SimConfig {
        let mut c = self.clone();
        c.traffic.major_rate_vph *= factor;
        c.traffic.minor_rate_vph *= factor;
        c.pedestrians.rate_per_crosswalk_ph *= factor;
        c.scenario.conflict_share *= factor;
        c
    }

    /// The same configuration with the scene's static clutter scaled by `factor`: the share of
    /// episodes with parked cars and the BEV's false detections per frame (0 with
    /// [`SimConfig::with_traffic_scaled`]`(0)`: a truly empty junction; 1: unchanged).
    pub fn with_clutter_scaled(&self, factor: f64) -> SimConfig {
        let mut c = self.clone();
        c.scenario.parked_share *= factor;
        c.bev.false_positives_per_frame *= factor;
        c
    }

    /// Checks every range rule; the first broken one is the error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, value: f64, rule: &'static str) -> ConfigError {
            ConfigError::OutOfRange {
                field,
                value: value.to_string(),
                rule,
            }
        }
        let prob = |field, v: f64| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(bad(field, v, "must be a probability in [0, 1]"))
            }
        };
        let nonneg = |field, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(field, v, "must be finite and >= 0"))
            }
        };
        let range = |field, r: [f64; 2]| {
            if r[0].is_finite() && r[1].is_finite() && 0.0 <= r[0] && r[0] <= r[1] {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange {
                    field,
                    value: format!("{r:?}"),
                    rule: "must be [lo, hi] with 0 <= lo <= hi",
                })
            }
        };
        if !(self.dt > 0.0 && self.dt <= 0.5) {
            return Err(bad("dt", self.dt, "must be in (0, 0.5] s"));
        }
        let t = &self.traffic;
        nonneg("traffic.major_rate_vph", t.major_rate_vph)?;
        nonneg("traffic.minor_rate_vph", t.minor_rate_vph)?;
        prob("traffic.non_yield_fraction", t.non_yield_fraction)?;
        prob("traffic.truck_fraction", t.truck_fraction)?;
        if t.critical_gaps_s
            .iter()
            .any(|g| !(g.is_finite() && *g > 0.0))
        {
            return Err(ConfigError::OutOfRange {
                field: "traffic.critical_gaps_s",
                value: format!("{:?}", t.critical_gaps_s),
                rule: "must be four gaps > 0 s",
            });
        }
        nonneg("traffic.critical_gap_sd", t.critical_gap_sd)?;
        range("traffic.reaction_time_s", t.reaction_time_s)?;
        range("traffic.speed_factor", t.speed_factor)?;
        if t.speed_factor[0] <= 0.0 {
            return Err(bad(
                "traffic.speed_factor",
                t.speed_factor[0],
                "must be > 0",
            ));
        }
        if t.turn_shares.iter().any(|v| !(v.is_finite() && *v >= 0.0))
            || t.turn_shares.iter().sum::<f64>() <= 0.0
        {
            return Err(ConfigError::OutOfRange {
                field: "traffic.turn_shares",
                value: format!("{:?}", t.turn_shares),
                rule: "must be three shares >= 0 with a positive sum",
            });
        }
        nonneg("traffic.warmup_s", t.warmup_s)?;
        let p = &self.pedestrians;
        nonneg("pedestrians.rate_per_crosswalk_ph", p.rate_per_crosswalk_ph)?;
        prob("pedestrians.careless_fraction", p.careless_fraction)?;
        range("pedestrians.speed_mps", p.speed_mps)?;
        if p.speed_mps[0] <= 0.0 {
            return Err(bad("pedestrians.speed_mps", p.speed_mps[0], "must be > 0"));
        }
        let b = &self.bev;
        nonneg("bev.range_m", b.range_m)?;
        prob("bev.detection_prob", b.detection_prob)?;
        nonneg("bev.pos_noise_m", b.pos_noise_m)?;
        nonneg("bev.heading_noise_rad", b.heading_noise_rad)?;
        nonneg("bev.vel_noise_mps", b.vel_noise_mps)?;
        nonneg("bev.false_positives_per_frame", b.false_positives_per_frame)?;
        nonneg("onboard.range_m", self.onboard.range_m)?;
        if !(self.onboard.fov_deg > 0.0 && self.onboard.fov_deg <= 360.0) {
            return Err(bad(
                "onboard.fov_deg",
                self.onboard.fov_deg,
                "must be in (0, 360]",
            ));
        }
        let v = &self.v2i;
        nonneg("v2i.uplink_latency_ms", v.uplink_latency_ms)?;
        nonneg("v2i.downlink_latency_ms", v.downlink_latency_ms)?;
        prob("v2i.loss", v.loss)?;
        nonneg("v2i.watchdog_ms", v.watchdog_ms)?;
        if !(v.watchdog_brake_mps2 > 0.0 && v.watchdog_brake_mps2.is_finite()) {
            return Err(bad(
                "v2i.watchdog_brake_mps2",
                v.watchdog_brake_mps2,
                "must be > 0",
            ));
        }
        let s = &self.scenario;
        prob("scenario.conflict_share", s.conflict_share)?;
        nonneg("scenario.conflict_window_s", s.conflict_window_s)?;
        range("scenario.cav_spawn_distance_m", s.cav_spawn_distance_m)?;
        range("scenario.cav_speed_mps", s.cav_speed_mps)?;
        nonneg("scenario.cav_stagger_s", s.cav_stagger_s)?;
        nonneg("scenario.control_zone_m", s.control_zone_m)?;
        if !(s.timeout_s > 0.0 && s.timeout_s.is_finite()) {
            return Err(bad("scenario.timeout_s", s.timeout_s, "must be > 0"));
        }
        prob("scenario.parked_share", s.parked_share)?;
        if !(s.off_road_m > 0.0 && s.off_road_m.is_finite()) {
            return Err(bad("scenario.off_road_m", s.off_road_m, "must be > 0"));
        }
        self.reward.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_the_clutter_scales_parked_cars_and_false_detections_only() {
        let base = SimConfig::default();
        assert_eq!(base.with_clutter_scaled(1.0), base);
        let bare = base.with_clutter_scaled(0.0);
        bare.validate().unwrap();
        assert!(base.scenario.parked_share > 0.0 && base.bev.false_positives_per_frame > 0.0);
        assert_eq!(bare.scenario.parked_share, 0.0);
        assert_eq!(bare.bev.false_positives_per_frame, 0.0);
        let mut rest = bare.clone();
        rest.scenario.parked_share = base.scenario.parked_share;
        rest.bev.false_positives_per_frame = base.bev.false_positives_per_frame;
        assert_eq!(rest, base, "nothing else changes");
    }

    #[test]
    fn scaling_the_traffic_scales_the_moving_road_users_only() {
        let base = SimConfig::default();
        assert_eq!(base.with_traffic_scaled(1.0), base);
        let empty = base.with_traffic_scaled(0.0);
        empty.validate().unwrap();
        assert_eq!(empty.traffic.major_rate_vph, 0.0);
        assert_eq!(empty.traffic.minor_rate_vph, 0.0);
        assert_eq!(empty.pedestrians.rate_per_crosswalk_ph, 0.0);
        assert_eq!(empty.scenario.conflict_share, 0.0);
        let half = base.with_traffic_scaled(0.5);
        assert_eq!(
            half.traffic.major_rate_vph,
            base.traffic.major_rate_vph / 2.0
        );
        let mut rest = half.clone();
        rest.traffic.major_rate_vph = base.traffic.major_rate_vph;
        rest.traffic.minor_rate_vph = base.traffic.minor_rate_vph;
        rest.pedestrians.rate_per_crosswalk_ph = base.pedestrians.rate_per_crosswalk_ph;
        rest.scenario.conflict_share = base.scenario.conflict_share;
        assert_eq!(rest, base, "nothing else changes");
    }

    #[test]
    fn defaults_are_valid_and_partial_files_keep_them() {
        SimConfig::default().validate().unwrap();
        let c = SimConfig::from_json(r#"{"traffic": {"non_yield_fraction": 0.2}}"#).unwrap();
        assert_eq!(c.traffic.non_yield_fraction, 0.2);
        assert_eq!(c.traffic.major_rate_vph, 200.0);
    }

    #[test]
    fn a_wrong_type_names_the_dotted_field_and_a_non_object_is_refused() {
        let e = SimConfig::from_json(r#"{"traffic": {"warmup_s": "soon"}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("field traffic.warmup_s: invalid type"), "{e}");
        let e = SimConfig::from_json(r#"{"traffic": {"bogus": 1}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("field traffic.bogus: unknown field"), "{e}");
        // The JSON error is said once, not once more as its source.
        assert!(e.matches("unknown field").count() == 1, "{e}");
        for text in ["[0.5]", "  []", "\n[1, 2]"] {
            let e = SimConfig::from_json(text).unwrap_err().to_string();
            assert!(
                e.contains("a JSON object of fields is needed, not an array"),
                "{text}: {e}"
            );
        }
        // Other non-objects, and text that is not JSON, get the parser's own words.
        for (text, words) in [
            ("0.5", "expected struct SimConfig"),
            ("\"x\"", "expected struct SimConfig"),
            ("nope", "expected ident"),
            ("timeout: 3", "expected ident"),
            ("- x", "invalid number"),
        ] {
            let e = SimConfig::from_json(text).unwrap_err().to_string();
            assert!(e.contains(words) && !e.contains("field"), "{text}: {e}");
        }
        // A parse error inside a key names the field as far as it is known, without `?`.
        let e = SimConfig::from_json(r#"{"traffic": {"warmup_s": 1,}}"#)
            .unwrap_err()
            .to_string();
        assert!(!e.contains('?'), "{e}");
        let e = SimConfig::from_json(r#"{"dt": 0.1} {"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("trailing characters"), "{e}");
        assert_eq!(SimConfig::from_json("{}").unwrap(), SimConfig::default());
    }

    #[test]
    fn bad_configs_name_the_field() {
        let e = SimConfig::from_json(r#"{"trafic": {}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `trafic`"), "{e}");
        let e = SimConfig::from_json(r#"{"v2i": {"loss": 1.5}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("v2i.loss") && e.contains("probability"), "{e}");
        let e = SimConfig::from_json(r#"{"dt": 0}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("dt"), "{e}");
        let e = SimConfig::from_json(r#"{"traffic": {"reaction_time_s": [2, 1]}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("traffic.reaction_time_s"), "{e}");
        let e = SimConfig::from_json("[1, 2").unwrap_err().to_string();
        assert!(e.contains("config"), "{e}");
    }
}
