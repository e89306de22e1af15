//! The SUMO reader on CARLA's towns (in `hil_sim/maps/carla`, and built in as `town03:730` …)
//! and on small broken networks written to a temporary folder.

use std::path::{Path, PathBuf};

use hil_sim::geom;
use hil_sim::map::{self, Map, MapError, Turn};
use hil_sim::sumo::{self, APPROACH_LENGTH_M};
use runtime::geometry::JunctionGeometry;

const CARLA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/carla");

/// The CARLA network `file` (always there: the towns are in the repository).
fn carla(file: &str) -> Option<PathBuf> {
    let p = Path::new(CARLA).join(file);
    assert!(p.exists(), "{} is missing from the repository", p.display());
    Some(p)
}

fn summary(m: &Map) -> String {
    let turns = |t| m.movements.iter().filter(|x| x.turn == t).count();
    format!(
        "{}: {} approaches ({} major), {} lanes, {} movements (L {} / S {} / R {}), {} routes, \
         {} conflicts, {} crosswalks, {} buildings, speed limit {:.2} m/s",
        m.name,
        m.approaches.len(),
        m.approaches.iter().filter(|a| a.major).count(),
        m.lanes.len(),
        m.movements.len(),
        turns(Turn::Left),
        turns(Turn::Straight),
        turns(Turn::Right),
        m.route_pairs().len(),
        m.conflicts.len(),
        m.crosswalks.len(),
        m.buildings.len(),
        m.speed_limit
    )
}

/// Heading change of a movement measured on its path: exit direction over the 5 m after
/// `s_exit` minus entry direction over the 5 m before `s_entry`.
fn heading_change(m: &map::Movement) -> f64 {
    let p = &m.path;
    let h_in = geom::heading(p.point_at(m.s_entry - 5.0), p.point_at(m.s_entry));
    let h_out = geom::heading(p.point_at(m.s_exit), p.point_at(m.s_exit + 5.0));
    geom::wrap(h_out - h_in)
}

/// Distance from `p` to the segment `a–b`.
fn segment_distance(p: geom::P2, a: geom::P2, b: geom::P2) -> f64 {
    let d = geom::sub(b, a);
    let t = (geom::dot(geom::sub(p, a), d) / geom::dot(d, d)).clamp(0.0, 1.0);
    geom::dist(p, geom::add(a, geom::scale(d, t)))
}

/// Where a path is not continuous, if anywhere.
///
/// SUMO writes straight road as a few far-apart points and curves with chords of up to about
/// 13 m, so "consecutive points within a few metres" does not hold for a good path; a gap or
/// sideways jump between two pieces (lane, internal lane, extension) shows instead as a sharp
/// kink, or as a long segment that leaves the direction of its neighbours. So: no kink sharper
/// than 60°, and segments longer than 10 m within 30° of the segments on either side.
fn discontinuity(path: &geom::Polyline) -> Option<String> {
    let pts = path.points();
    let h: Vec<f64> = pts.windows(2).map(|w| geom::heading(w[0], w[1])).collect();
    for k in 0..h.len() {
        if k > 0 {
            let turn = geom::wrap(h[k] - h[k - 1]).abs().to_degrees();
            if turn >= 60.0 {
                return Some(format!("a {turn:.0}° kink at point {k}"));
            }
        }
        let d = geom::dist(pts[k], pts[k + 1]);
        if d > 10.0 {
            let near = [k.checked_sub(1), Some(k + 1).filter(|&j| j < h.len())];
            for j in near.into_iter().flatten() {
                let off = geom::wrap(h[k] - h[j]).abs().to_degrees();
                if off >= 30.0 {
                    return Some(format!("a {d:.1} m segment at point {k} turns {off:.0}°"));
                }
            }
        }
    }
    None
}

/// The checks every SUMO junction map must pass; with `continuous`, every movement path must
/// also be continuous (see [`discontinuity`]). Returns the discontinuities found.
fn check_map(m: &Map, continuous: bool) -> Vec<String> {
    let mut kinks = Vec::new();
    let n = m.approaches.len();
    assert!(n >= 2, "{}", m.name);
    for (i, a) in m.approaches.iter().enumerate() {
        assert_eq!(usize::from(a.id), i);
        assert!(!a.in_lanes.is_empty() || !a.out_lanes.is_empty());
    }
    // Approaches run counter-clockwise: bearings from the centre to each road's lane ends grow.
    let bearing = |a: &map::Approach| {
        let l = a.in_lanes.first().or(a.out_lanes.first()).unwrap();
        let c = &m.lanes[*l].centre;
        let end = if a.in_lanes.is_empty() {
            c.points()[0]
        } else {
            *c.points().last().unwrap()
        };
        geom::heading(m.centre, end).rem_euclid(std::f64::consts::TAU)
    };
    let b: Vec<f64> = m.approaches.iter().map(bearing).collect();
    // Going round the approaches in id order winds once round the centre.
    let winding: f64 = (0..n)
        .map(|i| (b[(i + 1) % n] - b[i]).rem_euclid(std::f64::consts::TAU))
        .sum();
    assert!(
        (winding - std::f64::consts::TAU).abs() < 1e-6,
        "{}: {b:?}",
        m.name
    );

    for (i, mv) in m.movements.iter().enumerate() {
        let what = format!("{} movement #{i} ({} -> {})", m.name, mv.entry, mv.exit);
        // Starts a control zone before the junction.
        assert!(mv.s_entry >= 50.0, "{what}: s_entry {}", mv.s_entry);
        assert!((mv.s_entry - APPROACH_LENGTH_M).abs() < 1e-6, "{what}");
        assert!(
            mv.s_stop <= mv.s_entry && mv.s_stop >= mv.s_entry - 15.0,
            "{what}"
        );
        assert!(mv.path.length() - mv.s_exit >= 50.0, "{what}");
        if let Some(e) = discontinuity(&mv.path) {
            kinks.push(format!("{what}: {e}"));
        }
        // Its heading change matches its turn.
        assert_eq!(Turn::classify(heading_change(mv)), Some(mv.turn), "{what}");
        assert!(m.lanes[mv.in_lane].centre.length() > APPROACH_LENGTH_M - 1e-6);
        assert!(m.approaches[usize::from(mv.entry)]
            .in_lanes
            .contains(&mv.in_lane));
        assert!(m.approaches[usize::from(mv.exit)]
            .out_lanes
            .contains(&mv.out_lane));
        assert!(mv
            .yields_to
            .iter()
            .all(|&j| j < m.movements.len() && j != i));
    }
    // Buildings stay off every movement path, with at least half a lane to spare.
    for b in &m.buildings {
        assert_eq!(b.polygon.len(), 4);
        let edge_distance = |p: geom::P2| {
            (0..4)
                .map(|k| segment_distance(p, b.polygon[k], b.polygon[(k + 1) % 4]))
                .fold(f64::INFINITY, f64::min)
        };
        for mv in &m.movements {
            for w in mv.path.points().windows(2) {
                assert!(
                    !geom::segment_hits_polygon(&b.polygon, w[0], w[1]),
                    "{}: a building on a path",
                    m.name
                );
            }
            for &p in mv.path.resampled(1.0, 1000).points() {
                assert!(edge_distance(p) >= 2.0, "{}: a building by a path", m.name);
            }
        }
    }
    assert_eq!(m.crosswalks.len(), n);
    for c in &m.crosswalks {
        let mid = geom::scale(geom::add(c.a, c.b), 0.5);
        assert!(
            !m.in_junction(mid),
            "{}: crosswalk {c:?} in the junction",
            m.name
        );
    }
    let rm = m.route_map().expect("route map");
    assert_eq!(rm.approach_count() as usize, n);
    assert!(rm.contains([m.centre[0] as f32, m.centre[1] as f32]));
    let pairs = m.route_pairs();
    for &(e, x, _) in &pairs {
        assert!(rm.route(e, x).is_some());
    }
    // The runtime's conflict table holds every conflict between the routes' movements, with the
    // plant's right of way, and nothing else.
    let mut expected = 0;
    for (ia, &(ea, xa, ma)) in pairs.iter().enumerate() {
        let a = rm.route_index(ea, xa).unwrap();
        for (ib, &(eb, xb, mb)) in pairs.iter().enumerate() {
            let b = rm.route_index(eb, xb).unwrap();
            let plant = m.conflicts_of(ma).find(|c| c.0 == mb);
            let ours = rm.conflict(a, b);
            assert_eq!(
                plant.is_some(),
                ours.is_some(),
                "{}: {ea}->{xa} / {eb}->{xb}",
                m.name
            );
            let (Some(p), Some(c)) = (plant, ours) else {
                continue;
            };
            expected += usize::from(ia < ib);
            assert_eq!(c.a_yields, m.movements[ma].yields_to.contains(&mb));
            assert_eq!(c.b_yields, m.movements[mb].yields_to.contains(&ma));
            assert_eq!(c.merge, p.3);
            let route = rm.route_by_index(a).unwrap();
            assert!(c.a_span[0] <= c.a_span[1] && c.a_span[1] <= route.length());
            // Resampling changes arc lengths by at most a few per cent.
            assert!(
                (f64::from(c.a_span[0]) - p.1[0]).abs() <= 0.05 * p.1[0] + 0.5,
                "{c:?} {p:?}"
            );
        }
    }
    assert_eq!(rm.conflicts().count(), expected, "{}", m.name);
    assert!(!continuous || kinks.is_empty(), "{kinks:#?}");
    kinks
}

#[test]
fn town03_junction_730_is_a_four_way_priority_junction() {
    let Some(path) = carla("Town03.net.xml") else {
        return;
    };
    let m = sumo::load_junction(&path, "730").unwrap();
    eprintln!("{}", summary(&m));
    check_map(&m, true);
    assert_eq!(m.approaches.len(), 4);
    for t in [Turn::Left, Turn::Straight, Turn::Right] {
        assert!(m.movements.iter().any(|x| x.turn == t), "no {t:?} movement");
    }
    // Every entry reaches the three other roads and only those.
    assert_eq!(m.route_pairs().len(), 12);
    assert!(!m.conflicts.is_empty());
    assert!(m.conflicts.iter().any(|c| !c.merge));
    assert!(m.movements.iter().any(|x| !x.yields_to.is_empty()));
    // The north-south road (-2 / 3) has priority in the network, east-west (-19, 20) does not.
    let major: Vec<&str> = m
        .approaches
        .iter()
        .filter(|a| a.major)
        .map(|a| a.name.as_str())
        .collect();
    assert_eq!(major.len(), 2, "{major:?}");
    assert!(major.iter().any(|n| n.contains("in -2,")), "{major:?}");
    assert!(major.iter().any(|n| n.contains("in 3,")), "{major:?}");
    // Minor straight yields to major straight and not the other way round.
    let straight_from = |name: &str| {
        let a = m
            .approaches
            .iter()
            .find(|a| a.name.starts_with(name))
            .unwrap()
            .id;
        m.movements
            .iter()
            .position(|x| x.entry == a && x.turn == Turn::Straight)
            .unwrap()
    };
    let (minor, major) = (straight_from("in -19,"), straight_from("in 3,"));
    assert!(m.movements[minor].yields_to.contains(&major));
    assert!(!m.movements[major].yields_to.contains(&minor));
    assert!(m.movements[major].yields_to.is_empty());
    // Parking strips and the shared centre lane are not map lanes.
    assert!(m
        .lanes
        .iter()
        .all(|l| !["-19_0", "19_0", "20_0", "-20_0", "3_2", "2_2"].contains(&l.id.as_str())));
    // Approach ids run counter-clockwise from east: -19 (east), -2 (north), 20 (west), 3 (south).
    let names: Vec<&str> = m.approaches.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "in -19, out 19",
            "in -2, out 2",
            "in 20, out -20",
            "in 3, out -3"
        ]
    );
    assert!((m.speed_limit - 13.89).abs() < 1e-9);
    assert!(m.name.ends_with("Town03.net.xml:730"));
    assert!(!m.buildings.is_empty());
}

#[test]
fn junctions_of_other_towns_load() {
    for (file, id) in [("Town05.net.xml", "396"), ("Town07.net.xml", "169")] {
        let Some(path) = carla(file) else {
            return;
        };
        let info = sumo::junctions(&path).unwrap();
        let j = info.iter().find(|j| j.id == id).expect("junction exists");
        assert_eq!(j.kind, "priority", "{file}:{id} must be unsignalized");
        let m = sumo::load_junction(&path, id).unwrap();
        eprintln!("{}", summary(&m));
        check_map(&m, true);
        assert_eq!(m.approaches.len(), 4, "{file}:{id}");
        assert!(!m.conflicts.is_empty());
        assert!(m.movements.iter().any(|x| !x.yields_to.is_empty()));
    }
}

/// The safety filter leaves a turning route out of a vehicle's hypotheses when the vehicle is
/// faster than the turn's speed on the runtime's curvature
/// ([`runtime::safety::TURN_LAT_ACCEL_MPS2`]). The plant's drivers must take every turn of
/// every map slower than that, or the filter would not predict a car that is turning.
#[test]
fn the_filters_turn_speeds_are_above_the_plants_drivers_on_every_map() {
    let mut maps = vec![map::load("cross4").unwrap(), map::load("skew").unwrap()];
    for (file, id) in [
        ("Town03.net.xml", "730"),
        ("Town05.net.xml", "396"),
        ("Town07.net.xml", "169"),
    ] {
        if let Some(path) = carla(file) {
            maps.push(sumo::load_junction(&path, id).unwrap());
        }
    }
    for m in &maps {
        let info = hil_sim::world::movement_info(m);
        let routes = m.route_map().unwrap();
        for (mv, facts) in m.movements.iter().zip(&info) {
            let k = routes.route(mv.entry, mv.exit).unwrap().max_curvature();
            if k == 0.0 {
                continue;
            }
            let filter = f64::from((runtime::safety::TURN_LAT_ACCEL_MPS2 / k).sqrt());
            assert!(
                filter >= facts.curve_speed + 0.4,
                "{} {} -> {}: the filter's turn speed {filter:.2} m/s, the drivers' {:.2}",
                m.name,
                mv.entry,
                mv.exit,
                facts.curve_speed
            );
        }
    }
}

#[test]
fn the_same_junction_has_the_same_id_wherever_the_file_is() {
    let Some(path) = carla("Town03.net.xml") else {
        return;
    };
    let a = sumo::load_junction(&path, "730").unwrap();
    let b = sumo::load_junction(&path, "730").unwrap();
    assert_eq!(a, b);
    let dir = temp_dir("copy");
    let copy = dir.join("Town03.net.xml");
    std::fs::copy(&path, &copy).unwrap();
    let c = sumo::load_junction(&copy, "730").unwrap();
    remove(&copy);
    assert_eq!(a.id, c.id);
    assert_ne!(a.name, c.name);
    let other = sumo::load_junction(&path, "1019");
    if let Ok(o) = other {
        assert_ne!(o.id, a.id);
    }
    assert!(a.id >= 16, "ids below 16 belong to the built-in maps");
}

#[test]
fn map_spec_loads_a_sumo_junction() {
    let Some(path) = carla("Town03.net.xml") else {
        return;
    };
    let spec = format!("{}:730", path.display());
    let m = map::load(&spec).unwrap();
    assert_eq!(m.name, spec);
    assert_eq!(m.approaches.len(), 4);
    let e = map::load(&format!("{}:no-such-junction", path.display()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no junction 'no-such-junction'"), "{e}");
}

/// Every unsignalized junction of every town either loads and passes the checks, or is refused
/// with a reason; nothing panics. Paths are allowed kinks here (they are counted and printed):
/// CARLA's conversion leaves some junctions overlapping each other, with internal lanes that
/// double back or meet at sharp angles.
#[test]
fn every_unsignalized_carla_junction_loads_or_says_why() {
    let Some(dir) = carla("") else {
        return;
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".net.xml"))
        .collect();
    files.sort();
    let (mut loaded, mut refused, mut kinked) = (0, 0, 0);
    for f in &files {
        for j in sumo::junctions(f).unwrap() {
            match j.kind.as_str() {
                "internal" => continue,
                "traffic_light" => {
                    let e = sumo::load_junction(f, &j.id).unwrap_err().to_string();
                    assert!(e.contains("signalized"), "{e}");
                    continue;
                }
                _ => {}
            }
            match sumo::load_junction(f, &j.id) {
                Ok(m) => {
                    eprintln!("{}", summary(&m));
                    let kinks = check_map(&m, false);
                    if let Some(k) = kinks.first() {
                        kinked += 1;
                        eprintln!("  {} paths not continuous, e.g. {k}", kinks.len());
                    }
                    loaded += 1;
                }
                Err(e) => {
                    refused += 1;
                    eprintln!("refused: {e}");
                    assert!(
                        matches!(
                            e,
                            MapError::BadNetwork { .. } | MapError::BadGeometry { .. }
                        ),
                        "{e}"
                    );
                }
            }
        }
    }
    eprintln!("{loaded} junctions loaded ({kinked} with discontinuous paths), {refused} refused");
    assert!(loaded >= 3);
}

// ---------------------------------------------------------------------------------------------
// Broken input.

/// A fresh folder under the system temp dir for this test process.
fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hil_sim-sumo-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Removes a file written by a test and its folder.
fn remove(file: &Path) {
    if let Some(dir) = file.parent() {
        let _ = std::fs::remove_dir_all(dir);
    }
}

fn write(tag: &str, text: &str) -> PathBuf {
    let p = temp_dir(tag).join("net.net.xml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The junction area of [`tiny_net`]: the roads' kerbs 10 m from the centre, corners cut.
const TINY_SHAPE: &str =
    "10,-3.2 10,3.2 5,5 3.2,10 -3.2,10 -5,5 -10,3.2 -10,-3.2 -5,-5 -3.2,-10 3.2,-10 5,-5";

/// A small valid network: a 4-way junction `C` with 100 m single-lane two-way roads to the east
/// (`e`), north (`n`), west (`w`) and south (`s`), no internal lanes, and (if `requests`) an
/// all-zero request row per connection.
fn tiny_net(junction_type: &str, requests: bool) -> String {
    let mut edges = String::new();
    let mut conns = String::new();
    let roads = [("e", 0.0f64), ("n", 90.0), ("w", 180.0), ("s", 270.0)];
    let mut inc = Vec::new();
    for (name, deg) in roads {
        let u = geom::unit(deg.to_radians());
        let left = [-u[1], u[0]];
        let at = |t: f64, off: f64| geom::add(geom::scale(u, t), geom::scale(left, off));
        let (fa, fb) = (at(110.0, 1.6), at(10.0, 1.6));
        let (ta, tb) = (at(10.0, -1.6), at(110.0, -1.6));
        edges += &format!(
            r#"<edge id="-{name}" from="{name}" to="C"><lane id="-{name}_0" index="0" speed="13.89" width="3.2" shape="{:.2},{:.2} {:.2},{:.2}"/></edge>
<edge id="{name}" from="C" to="{name}"><lane id="{name}_0" index="0" speed="13.89" width="3.2" shape="{:.2},{:.2} {:.2},{:.2}"/></edge>
"#,
            fa[0], fa[1], fb[0], fb[1], ta[0], ta[1], tb[0], tb[1]
        );
        inc.push(format!("-{name}_0"));
    }
    // Connections in junction-index order: per incoming lane (listed order), right, straight,
    // left.
    let mut n_links = 0;
    for (k, (name, _)) in roads.iter().enumerate() {
        for d in [3, 2, 1] {
            let to = roads[(k + d) % 4].0;
            conns += &format!(
                r#"<connection from="-{name}" to="{to}" fromLane="0" toLane="0" state="m"/>
"#
            );
            n_links += 1;
        }
    }
    let mut rows = String::new();
    if requests {
        for i in 0..n_links {
            rows += &format!(
                r#"<request index="{i}" response="{}" foes="{}" cont="0"/>"#,
                "0".repeat(n_links),
                "0".repeat(n_links)
            );
        }
    }
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
{edges}<junction id="C" type="{junction_type}" x="0" y="0" incLanes="{}" intLanes="" shape="{TINY_SHAPE}">{rows}</junction>
<junction id="e" type="dead_end" x="110" y="0" incLanes="e_0" intLanes="" shape="110,0 110,3"/>
{conns}</net>
"#,
        inc.join(" ")
    )
}

#[test]
fn a_tiny_network_without_internal_lanes_loads() {
    let p = write("tiny", &tiny_net("priority", true));
    let m = sumo::load_junction(&p, "C").unwrap();
    remove(&p);
    check_map(&m, true);
    assert_eq!(m.approaches.len(), 4);
    assert_eq!(m.movements.len(), 12);
    assert_eq!(m.buildings.len(), 4);
    // All-zero responses: nobody yields, every road is major.
    assert!(m.approaches.iter().all(|a| a.major));
    assert!(m.movements.iter().all(|x| x.yields_to.is_empty()));
    // Without request rows the built-in priority rule applies: equal roads, left turns yield.
    let p = write("tiny-norows", &tiny_net("priority", false));
    let m = sumo::load_junction(&p, "C").unwrap();
    remove(&p);
    assert!(m.approaches.iter().all(|a| !a.major));
    let left = m.movements.iter().find(|x| x.turn == Turn::Left).unwrap();
    assert!(!left.yields_to.is_empty());
}

fn bad_network(tag: &str, text: &str) -> String {
    let p = write(tag, text);
    let e = sumo::load_junction(&p, "C").unwrap_err();
    remove(&p);
    assert!(matches!(e, MapError::BadNetwork { .. }), "{tag}: {e}");
    let s = e.to_string();
    assert!(s.contains(&p.display().to_string()), "{tag}: {s}");
    s
}

#[test]
fn missing_file_is_an_io_error() {
    let p = temp_dir("missing").join("absent.net.xml");
    let e = sumo::load_junction(&p, "1").unwrap_err();
    remove(&p);
    assert!(matches!(e, MapError::Io { .. }), "{e}");
    assert!(e.to_string().contains("absent.net.xml"));
}

#[test]
fn broken_networks_are_refused_with_the_reason() {
    let good = tiny_net("priority", true);
    let cases: Vec<(&str, String, &str)> = vec![
        ("not-xml", "this is not <xml".into(), "not XML"),
        ("empty", String::new(), "not XML"),
        (
            "not-net",
            "<routes><vehicle id=\"a\"/></routes>".into(),
            "root element is <routes>",
        ),
        (
            "no-junction",
            good.replace(r#"<junction id="C""#, r#"<junction id="D""#),
            "no junction 'C'; the network has 2 junctions, e.g. D, e",
        ),
        (
            "internal",
            tiny_net("internal", true),
            "is an internal junction",
        ),
        ("dead-end", tiny_net("dead_end", true), "is a dead end"),
        (
            "signalized",
            tiny_net("traffic_light", true),
            "is signalized",
        ),
        ("odd-type", tiny_net("district", true), "type=\"district\""),
        (
            "bad-shape-number",
            good.replace("shape=\"10,-3.2 10,3.2", "shape=\"10,-3.2 1x,3.2"),
            "junction 'C': shape point 2 ('1x,3.2')",
        ),
        (
            "nan-shape",
            good.replace("shape=\"10,-3.2 10,3.2", "shape=\"10,-3.2 nan,3.2"),
            "point 2 ('nan,3.2')",
        ),
        (
            "flat-junction",
            good.replace(TINY_SHAPE, "10,10 -10,10 10,10"),
            "encloses no area",
        ),
        (
            "bad-lane-shape",
            good.replacen("shape=\"110.00,", "shape=\"110.00;", 1),
            "lane '-e_0': shape point 1",
        ),
        (
            "missing-lane",
            good.replace("incLanes=\"-e_0", "incLanes=\"-q_0"),
            "incoming lane '-q_0' is not in the network",
        ),
        (
            "bad-response",
            good.replace("response=\"000000000000\"", "response=\"00000000000x\""),
            "is not a string of 0 and 1",
        ),
        (
            "few-requests",
            good.replacen(
                r#"<request index="11" response="000000000000" foes="000000000000" cont="0"/>"#,
                "",
                1,
            ),
            "12 connections from its incoming lanes but only 11 request rows",
        ),
        (
            "bad-lane-index",
            good.replace("toLane=\"0\"", "toLane=\"7\""),
            "has no lane 7",
        ),
        (
            "bad-speed",
            good.replace("speed=\"13.89\"", "speed=\"fast\""),
            "speed 'fast'",
        ),
        (
            "footpaths-only",
            good.replace("speed=\"13.89\"", "speed=\"13.89\" allow=\"pedestrian\""),
            "0 usable approaches",
        ),
    ];
    for (tag, text, want) in cases {
        let e = bad_network(tag, &text);
        assert!(e.contains(want), "{tag}: {e}");
    }
}

#[test]
fn the_carla_towns_are_built_in_under_short_names() {
    let short = map::load("town03:730").unwrap();
    let by_path = map::load(&format!("{CARLA}/Town03.net.xml:730")).unwrap();
    assert_eq!(short.name, "town03:730");
    assert_eq!(
        short.id, by_path.id,
        "the wire id comes from the file name either way"
    );
    assert_eq!(short.movements.len(), by_path.movements.len());
    assert_eq!(
        short.route_map().unwrap(),
        by_path.route_map().unwrap(),
        "the same junction"
    );
    assert_eq!(
        map::load("Town03:730").unwrap().movements.len(),
        short.movements.len()
    );
    for (name, file, _) in map::CARLA_TOWNS {
        assert!(Path::new(CARLA).join(file).is_file(), "{name}");
    }
    assert!(Path::new(CARLA).join("LICENSE-CARLA.txt").is_file());
    let e = map::load("town99:1").unwrap_err().to_string();
    assert!(
        e.contains("unknown map 'town99:1'") && e.contains("town03:730"),
        "{e}"
    );
    let e = map::load("town03:999999").unwrap_err().to_string();
    assert!(e.contains("town03") && e.contains("999999"), "{e}");
}
