//! The TraCI client against the real SUMO (`$SUMO_HOME/bin/sumo`) on a tiny network:
//! a straight 3-lane road 0 → 700 → 1000 m along +x, lanes 3.6 m wide, centred on y = 0.
//! SUMO missing is a failure naming `scripts/setup`, never a skip.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use convoy_sumo_bridge::traci::constants::{sim_var, vehicle, vehicle_var};
use convoy_sumo_bridge::traci::{
    free_port, Client, Color, MoveToXY, SumoProcess, TraciError, Value,
};

const STEP: f64 = 0.025;
/// Lane centres (y, m) of the generated network, lane 0 (rightmost) first.
const LANE_Y: [f64; 3] = [-3.6, 0.0, 3.6];
const VARS: [u8; 3] = [
    vehicle_var::POSITION,
    vehicle_var::SPEED,
    vehicle_var::LANE_INDEX,
];

struct Fixture {
    sumo: PathBuf,
    dir: PathBuf,
    config: PathBuf,
}

impl Fixture {
    fn args(&self, seed: u32) -> Vec<String> {
        [
            "-c",
            &self.config.display().to_string(),
            "--step-length",
            &STEP.to_string(),
            "--seed",
            &seed.to_string(),
            "--no-step-log",
            "true",
            "-X",
            "never",
            "--collision.action",
            "none",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    }
}

fn sumo_home() -> PathBuf {
    if let Some(home) = std::env::var_os("SUMO_HOME").filter(|h| !h.is_empty()) {
        return PathBuf::from(home);
    }
    let out = Command::new("python3")
        .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
        .output();
    match out {
        Ok(o) if o.status.success() => PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()),
        _ => panic!(
            "SUMO not found: SUMO_HOME is unset and `python3 -c 'import sumo'` failed; \
             run scripts/setup to install eclipse-sumo"
        ),
    }
}

fn run(cmd: &mut Command) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The network, routes and config, built once per test binary.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let home = sumo_home();
        let sumo = home.join("bin/sumo");
        let netconvert = home.join("bin/netconvert");
        for bin in [&sumo, &netconvert] {
            assert!(
                bin.is_file(),
                "{} does not exist: SUMO is not installed; run scripts/setup",
                bin.display()
            );
        }
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join("traci_sumo")
            .join(std::process::id().to_string());
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).unwrap();
        write(
            "road.nod.xml",
            r#"<nodes>
    <node id="n0" x="0" y="0"/>
    <node id="n1" x="700" y="0"/>
    <node id="n2" x="1000" y="0"/>
</nodes>
"#,
        );
        write(
            "road.edg.xml",
            r#"<edges>
    <edge id="e0" from="n0" to="n1" numLanes="3" speed="35" width="3.6" spreadType="center"/>
    <edge id="e1" from="n1" to="n2" numLanes="3" speed="35" width="3.6" spreadType="center"/>
</edges>
"#,
        );
        write(
            "road.rou.xml",
            r#"<routes>
    <route id="r0" edges="e0 e1"/>
    <vehicle id="v0" route="r0" depart="0" departLane="0" departPos="10" departSpeed="10"/>
    <vehicle id="v1" route="r0" depart="0" departLane="1" departPos="40" departSpeed="10"/>
</routes>
"#,
        );
        write(
            "road.sumocfg",
            r#"<configuration>
    <input>
        <net-file value="road.net.xml"/>
        <route-files value="road.rou.xml"/>
    </input>
</configuration>
"#,
        );
        run(Command::new(&netconvert)
            .current_dir(&dir)
            .args([
                "--node-files",
                "road.nod.xml",
                "--edge-files",
                "road.edg.xml",
            ])
            .args(["--output-file", "road.net.xml"])
            .args([
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
            ]));
        Fixture {
            sumo,
            config: dir.join("road.sumocfg"),
            dir,
        }
    })
}

/// SUMO on a fresh port, stderr in `<test>.log`, 10 s timeouts everywhere.
fn start(test: &str) -> (SumoProcess, Client) {
    start_with(test, &fixture().args(1))
}

fn start_with(test: &str, args: &[String]) -> (SumoProcess, Client) {
    let f = fixture();
    let port = free_port().unwrap();
    let log = f.dir.join(format!("{test}.log"));
    let (sumo, mut client) =
        SumoProcess::start(&f.sumo, args, port, &log, Duration::from_secs(20)).unwrap();
    client
        .set_timeouts(Duration::from_secs(10), Duration::from_secs(10))
        .unwrap();
    (sumo, client)
}

/// Step until `id` is in the network; returns the number of steps taken.
fn step_until_present(client: &mut Client, id: &str) -> usize {
    for n in 1..=100 {
        client.simulation_step().unwrap();
        if client.vehicle_ids().unwrap().iter().any(|v| v == id) {
            return n;
        }
    }
    panic!("{id} did not appear within 100 steps");
}

fn position(client: &mut Client, id: &str) -> (f64, f64) {
    client.vehicle_position(id).unwrap()
}

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-6
}

/// Named `traci::…` so that `cargo test -p convoy-sumo-bridge traci` selects them.
mod traci {
    use super::*;

    #[test]
    fn get_version_reports_api_at_least_20() {
        let (_sumo, mut client) = start("version");
        let (api, version) = client.get_version().unwrap();
        assert!(api >= 20, "API {api}");
        assert!(version.starts_with("SUMO "), "{version}");
        assert!(near(client.delta_t().unwrap(), STEP));
        assert_eq!(client.min_expected().unwrap(), 2);
    }

    #[test]
    fn depart_0_vehicles_appear_after_the_first_step_on_their_lane_centres() {
        let (_sumo, mut client) = start("appear");
        assert!(client.vehicle_ids().unwrap().is_empty());
        assert_eq!(step_until_present(&mut client, "v0"), 1);
        assert!(near(client.time().unwrap(), STEP));
        let mut ids = client.vehicle_ids().unwrap();
        ids.sort();
        assert_eq!(ids, ["v0", "v1"]);
        assert_eq!(client.vehicle_lane_index("v0").unwrap(), 0);
        assert_eq!(client.vehicle_lane_index("v1").unwrap(), 1);
        assert!(near(position(&mut client, "v0").1, LANE_Y[0]));
        assert!(near(position(&mut client, "v1").1, LANE_Y[1]));
        assert!(near(client.vehicle_length("v0").unwrap(), 5.0));
        assert!(near(client.vehicle_width("v0").unwrap(), 1.8));
        assert!(near(client.vehicle_angle("v0").unwrap(), 90.0));
    }

    #[test]
    fn subscriptions_deliver_position_speed_and_lane_every_step() {
        let (_sumo, mut client) = start("subscribe");
        step_until_present(&mut client, "v1");
        let first = client.subscribe_vehicle("v0", &VARS).unwrap();
        assert_eq!((first.response_id, first.object_id.as_str()), (0xe4, "v0"));
        client
            .subscribe_simulation(&[sim_var::TIME, sim_var::MIN_EXPECTED])
            .unwrap();
        let mut last_x = first
            .get(vehicle_var::POSITION)
            .unwrap()
            .as_position2d()
            .unwrap()
            .0;
        for step in 2..=80 {
            let subs = client.simulation_step().unwrap();
            assert_eq!(subs.len(), 2, "step {step}: {subs:?}");
            let v0 = subs.iter().find(|s| s.object_id == "v0").unwrap();
            let ids: Vec<u8> = v0.values.iter().map(|(v, _)| *v).collect();
            assert_eq!(ids, VARS);
            let (x, y) = v0
                .get(vehicle_var::POSITION)
                .unwrap()
                .as_position2d()
                .unwrap();
            let speed = v0.get(vehicle_var::SPEED).unwrap().as_f64().unwrap();
            assert!(
                x > last_x && speed > 0.0,
                "step {step}: x {x} after {last_x}, v {speed}"
            );
            assert!(near(y, LANE_Y[0]));
            assert_eq!(v0.get(vehicle_var::LANE_INDEX), Some(&Value::Int(0)));
            last_x = x;
            let sim = subs.iter().find(|s| s.response_id == 0xeb).unwrap();
            let t = sim.get(sim_var::TIME).unwrap().as_f64().unwrap();
            assert!(
                (t - f64::from(step) * STEP).abs() < 1e-9,
                "step {step}: t {t}"
            );
        }
        client.unsubscribe_vehicle("v0").unwrap();
        let subs = client.simulation_step().unwrap();
        assert_eq!(subs.len(), 1, "{subs:?}");
    }

    #[test]
    fn move_to_xy_puts_the_vehicle_where_asked() {
        let (_sumo, mut client) = start("move");
        step_until_present(&mut client, "v0");
        client.set_speed_mode("v0", 0).unwrap();
        client.set_lane_change_mode("v0", 0).unwrap();
        client
            .move_to_xy(&MoveToXY::new("v0", 300.0, LANE_Y[2], 90.0))
            .unwrap();
        client.simulation_step().unwrap();
        let (x, y) = position(&mut client, "v0");
        assert!(near(x, 300.0) && near(y, LANE_Y[2]), "at ({x}, {y})");
        // SUMO reports its own speed, not the jump's implied ~12 000 m/s.
        let v = client.vehicle_speed("v0").unwrap();
        assert!(v > 0.0 && v < 50.0, "speed {v}");
        assert_eq!(client.vehicle_lane_index("v0").unwrap(), 2);
        // Between two lane centres, with keepRoute 2 the vehicle sits exactly there.
        client
            .move_to_xy(&MoveToXY::new("v0", 320.0, 1.0, 90.0))
            .unwrap();
        client.simulation_step().unwrap();
        let (x, y) = position(&mut client, "v0");
        assert!(near(x, 320.0) && near(y, 1.0), "at ({x}, {y})");
    }

    #[test]
    fn step_with_moves_several_vehicles_in_one_message() {
        let (_sumo, mut client) = start("batch");
        step_until_present(&mut client, "v1");
        client.subscribe_vehicle("v0", &VARS).unwrap();
        client.subscribe_vehicle("v1", &VARS).unwrap();
        for i in 0..40 {
            let x = 200.0 + f64::from(i) * 0.75;
            let moves = [
                MoveToXY::new("v0", x, LANE_Y[1], 90.0),
                MoveToXY::new("v1", x + 20.0, LANE_Y[2], 90.0),
            ];
            let subs = client.step_with(&moves).unwrap();
            let at = |id: &str| {
                let s = subs.iter().find(|s| s.object_id == id).unwrap();
                s.get(vehicle_var::POSITION)
                    .unwrap()
                    .as_position2d()
                    .unwrap()
            };
            let (x0, y0) = at("v0");
            let (x1, y1) = at("v1");
            assert!(near(x0, x) && near(y0, LANE_Y[1]), "v0 at ({x0}, {y0})");
            assert!(
                near(x1, x + 20.0) && near(y1, LANE_Y[2]),
                "v1 at ({x1}, {y1})"
            );
        }
    }

    #[test]
    fn an_unknown_vehicle_is_a_status_error_and_sumo_carries_on() {
        let (_sumo, mut client) = start("unknown");
        step_until_present(&mut client, "v0");
        match client.vehicle_get("ghost", vehicle_var::SPEED) {
            Err(TraciError::Status {
                command,
                code,
                description,
                ..
            }) => {
                assert_eq!((command, code), (vehicle::GET, 0xff));
                assert!(description.contains("ghost"), "{description}");
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            client.set_speed("ghost", 1.0),
            Err(TraciError::Status { .. })
        ));
        let t0 = client.time().unwrap();
        let moves = [
            MoveToXY::new("v0", 100.0, 0.0, 90.0),
            MoveToXY::new("ghost", 100.0, 0.0, 90.0),
        ];
        match client.step_with(&moves) {
            Err(TraciError::Status {
                command, object, ..
            }) => {
                assert_eq!((command, object.as_str()), (vehicle::SET, "ghost"));
            }
            other => panic!("{other:?}"),
        }
        // SUMO goes on with the rest of the message: the step after the failed move ran.
        let t1 = client.time().unwrap();
        assert!((t1 - t0 - STEP).abs() < 1e-9, "time {t0} -> {t1}");
        client.simulation_step().unwrap();
        assert!(client.time().unwrap() > t1);
    }

    /// Positions of v0 and v1 over `steps` steps, from subscriptions.
    fn trajectory(client: &mut Client, steps: usize) -> Vec<(String, f64, f64)> {
        step_until_present(client, "v1");
        client.subscribe_vehicle("v0", &VARS).unwrap();
        client.subscribe_vehicle("v1", &VARS).unwrap();
        let mut out = Vec::new();
        for _ in 0..steps {
            for s in client.simulation_step().unwrap() {
                let (x, y) = s
                    .get(vehicle_var::POSITION)
                    .unwrap()
                    .as_position2d()
                    .unwrap();
                out.push((s.object_id, x, y));
            }
        }
        out
    }

    #[test]
    fn load_with_the_same_seed_repeats_the_run_exactly() {
        let args = fixture().args(1);
        let (_sumo, mut client) = start_with("load", &args);
        let first = trajectory(&mut client, 400);
        assert_eq!(first.len(), 800);
        client.load(&args).unwrap();
        assert!(near(client.time().unwrap(), 0.0));
        // load drops every subscription.
        assert!(client.simulation_step().unwrap().is_empty());
        client.load(&args).unwrap();
        let second = trajectory(&mut client, 400);
        assert_eq!(first, second);
        client.load(&fixture().args(2)).unwrap();
        let other_seed = trajectory(&mut client, 400);
        assert_ne!(
            first, other_seed,
            "the seed has no effect: the test proves nothing"
        );
    }

    #[test]
    fn close_makes_sumo_exit_0() {
        let (mut sumo, mut client) = start("close");
        client.simulation_step().unwrap();
        client.close().unwrap();
        let status = sumo.wait_timeout(Duration::from_secs(10)).unwrap();
        assert!(status.is_some_and(|s| s.success()), "{status:?}");
        assert!(matches!(client.time(), Err(TraciError::Unusable { .. })));
    }

    #[test]
    fn killing_sumo_mid_run_is_an_error_on_the_next_call() {
        let (mut sumo, mut client) = start("kill");
        step_until_present(&mut client, "v0");
        sumo.kill().unwrap();
        let t0 = Instant::now();
        let err = client.simulation_step().unwrap_err();
        assert!(
            matches!(err, TraciError::Closed | TraciError::Io { .. }),
            "{err:?}"
        );
        assert!(t0.elapsed() < Duration::from_secs(5));
        assert!(client.simulation_step().is_err());
    }

    #[test]
    fn a_missing_binary_is_a_clear_error() {
        let f = fixture();
        let missing = f.dir.join("no-such-dir/sumo");
        let err = SumoProcess::start(
            &missing,
            &f.args(1),
            1,
            &f.dir.join("missing.log"),
            Duration::from_secs(5),
        )
        .unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, TraciError::Io { .. }), "{err:?}");
        assert!(
            text.contains(&missing.display().to_string()) && text.contains("not installed"),
            "{text}"
        );
    }

    #[test]
    fn a_bad_config_is_reported_with_sumo_stderr() {
        let f = fixture();
        let args = vec![
            "-c".to_owned(),
            f.dir.join("nope.sumocfg").display().to_string(),
        ];
        let port = free_port().unwrap();
        let err = SumoProcess::start(
            &f.sumo,
            &args,
            port,
            &f.dir.join("badcfg.log"),
            Duration::from_secs(20),
        )
        .unwrap_err();
        match err {
            TraciError::SumoExited {
                status,
                stderr_tail,
            } => {
                assert!(!status.contains("code: 0"), "{status}");
                assert!(stderr_tail.contains("nope.sumocfg"), "{stderr_tail}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_context_subscription_lists_the_neighbours() {
        let (_sumo, mut client) = start("context");
        step_until_present(&mut client, "v1");
        let block = client
            .subscribe_context(
                vehicle::SUBSCRIBE_CONTEXT,
                "v0",
                vehicle::GET,
                100.0,
                &[vehicle_var::POSITION],
            )
            .unwrap();
        assert_eq!(block.response_id, vehicle::RESPONSE_SUBSCRIBE_CONTEXT);
        for _ in 0..5 {
            let subs = client.simulation_step().unwrap();
            assert_eq!(subs.len(), 1);
            let ctx = subs[0].context.as_ref().unwrap();
            assert_eq!(ctx.domain, vehicle::GET);
            let mut ids: Vec<&str> = ctx.objects.iter().map(|o| o.id.as_str()).collect();
            ids.sort();
            assert_eq!(ids, ["v0", "v1"]);
            for o in &ctx.objects {
                assert!(matches!(
                    o.values[..],
                    [(vehicle_var::POSITION, Ok(Value::Position2D(..)))]
                ));
            }
        }
    }

    #[test]
    fn load_with_bad_arguments_is_explained_by_sumo_stderr() {
        let (mut sumo, mut client) = start("badload");
        client.simulation_step().unwrap();
        let bad = vec![
            "-c".to_owned(),
            fixture().dir.join("gone.sumocfg").display().to_string(),
        ];
        // SUMO accepts the load, then quits: the failure shows on the next call.
        let err = match client.load(&bad) {
            Ok(()) => client.simulation_step().unwrap_err(),
            Err(e) => e,
        };
        match sumo.explain(err) {
            TraciError::SumoExited { stderr_tail, .. } => {
                assert!(stderr_tail.contains("gone.sumocfg"), "{stderr_tail}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn setters_take_effect() {
        let (_sumo, mut client) = start("setters");
        step_until_present(&mut client, "v0");
        let red = Color::rgb(255, 0, 0);
        client.set_color("v0", red).unwrap();
        assert_eq!(
            client.vehicle_get("v0", vehicle_var::COLOR).unwrap(),
            Value::Color(red)
        );
        client
            .vehicle_set("v0", vehicle_var::SPEED_MODE, &Value::Int(0))
            .unwrap();
        assert_eq!(
            client.vehicle_get("v0", vehicle_var::SPEED_MODE).unwrap(),
            Value::Int(0)
        );
        client.set_speed_mode("v0", 31).unwrap();
        client.set_speed("v0", 5.0).unwrap();
        for _ in 0..200 {
            client.simulation_step().unwrap();
        }
        assert!((client.vehicle_speed("v0").unwrap() - 5.0).abs() < 1e-9);
        client.set_speed("v0", -1.0).unwrap();
        client.simulation_step().unwrap();
        assert!(client.vehicle_speed("v0").unwrap() > 5.0);
    }

    #[test]
    fn adopting_several_vehicles_is_one_message_with_every_block_in_order() {
        let (_sumo, mut client) = start("adopt");
        step_until_present(&mut client, "v1");
        let blocks = client
            .adopt_vehicles(&[("v1", None), ("v0", Some(0))], &VARS)
            .unwrap();
        let ids: Vec<&str> = blocks.iter().map(|b| b.object_id.as_str()).collect();
        assert_eq!(ids, ["v1", "v0"]);
        assert!(blocks.iter().all(|b| b.values.len() == VARS.len()));
        let mode = |client: &mut Client, id: &str, var: u8| client.vehicle_get(id, var).unwrap();
        assert_eq!(
            mode(&mut client, "v0", vehicle_var::SPEED_MODE),
            Value::Int(0)
        );
        assert_eq!(
            mode(&mut client, "v0", vehicle_var::LANE_CHANGE_MODE),
            Value::Int(0)
        );
        assert_ne!(
            mode(&mut client, "v1", vehicle_var::SPEED_MODE),
            Value::Int(0)
        );
        // The reference's CAVs keep SUMO's default speed mode (31): a speed mode given
        // is the one set.
        client.adopt_vehicles(&[("v1", Some(31))], &VARS).unwrap();
        assert_eq!(
            mode(&mut client, "v1", vehicle_var::SPEED_MODE),
            Value::Int(31)
        );
        assert_eq!(
            mode(&mut client, "v1", vehicle_var::LANE_CHANGE_MODE),
            Value::Int(0)
        );
        // Both subscriptions deliver from the next step on.
        let subs = client.simulation_step().unwrap();
        for id in ["v0", "v1"] {
            assert!(
                subs.iter().any(|s| s.object_id == id),
                "{id} not subscribed"
            );
        }
        // An unknown vehicle fails the batch with its name, and the client stays usable.
        match client.adopt_vehicles(&[("ghost", Some(0))], &VARS) {
            Err(TraciError::Status { object, .. }) => assert_eq!(object, "ghost"),
            other => panic!("{other:?}"),
        }
        assert!(client.adopt_vehicles(&[], &VARS).unwrap().is_empty());
        client.simulation_step().unwrap();
    }
}

/// The road the bridge generates, driven as the bridge drives it.
mod generated {
    use super::*;
    use convoy_scenario::Scenario;
    use convoy_sumo_bridge::generate::Generate;

    /// A CAV moved by `moveToXY` at 25 m/s keeps a reported speed of 25 m/s across
    /// the 700 m edge boundary (with netconvert's junction lane it read 29.04 m/s on the
    /// first step past it and took more than 10 steps to come back within 0.1), under
    /// either profile's speed mode (ours 0, the reference's 31: SUMO's own checks).
    #[test]
    fn a_cav_moved_across_the_edge_boundary_keeps_its_speed() {
        for (name, mut s) in [
            ("generated", Scenario::default()),
            ("generated-reference", Scenario::reference()),
        ] {
            s.traffic.env_vehicles = 0;
            let dir = fixture().dir.join(name);
            let files = s
                .write_sumo_files(&dir, 1, &sumo_home().join("bin/netconvert"))
                .unwrap();
            let mut args = fixture().args(1);
            args[1] = files.config.display().to_string();
            let (_sumo, mut client) = start_with(name, &args);
            let id = s.convoy.slots()[0].id.as_str().to_owned();
            step_until_present(&mut client, &id);
            client
                .set_speed_mode(&id, i32::from(s.convoy.speed_mode))
                .unwrap();
            client.set_lane_change_mode(&id, 0).unwrap();
            let (mut x, y) = position(&mut client, &id);
            let boundary = s.road.first_edge;
            let (speed, dx) = (25.0, 25.0 * STEP);
            let mut worst = (0.0f64, 0.0);
            let mut step = 0;
            while x < boundary + 60.0 {
                // One jump to 60 m before the boundary, then 25 m/s; the speed is
                // checked from 40 m before it, after the jump's reported speed has
                // passed.
                x = if x < boundary - 60.0 {
                    boundary - 60.0
                } else {
                    x + dx
                };
                client.move_to_xy(&MoveToXY::new(&id, x, y, 90.0)).unwrap();
                client.simulation_step().unwrap();
                step += 1;
                let v = client.vehicle_speed(&id).unwrap();
                if x > boundary - 40.0 && (v - speed).abs() > worst.0.abs() {
                    worst = (v - speed, x);
                }
            }
            assert!(step > 150, "{name}: {step} steps");
            assert!(
                worst.0.abs() < 0.1,
                "{name}: reported speed {:+.3} m/s off at x = {:.3} m",
                worst.0,
                worst.1
            );
        }
    }

    /// `convoy.speed_mode`: under the reference's 31 SUMO reports a CAV placed 2 m/s
    /// slower than its last speed at most `emergencyDecel` · dt (50 · 0.025 = 1.25 m/s)
    /// slower, a step later the placement's speed; under ours, 0, the placement's at once.
    #[test]
    fn the_reference_speed_mode_reports_a_hard_deceleration_a_step_late() {
        let reference = Scenario::reference();
        for (mode, want) in [(reference.convoy.speed_mode, 23.75), (0, 23.0)] {
            let mut s = reference.clone();
            s.traffic.env_vehicles = 0;
            s.convoy.speed_mode = mode;
            let name = format!("speed-mode-{mode}");
            let dir = fixture().dir.join(&name);
            let files = s
                .write_sumo_files(&dir, 1, &sumo_home().join("bin/netconvert"))
                .unwrap();
            let mut args = fixture().args(1);
            args[1] = files.config.display().to_string();
            let (_sumo, mut client) = start_with(&name, &args);
            let id = s.convoy.slots()[0].id.as_str().to_owned();
            step_until_present(&mut client, &id);
            client
                .adopt_vehicles(&[(&id, Some(i32::from(s.convoy.speed_mode)))], &VARS)
                .unwrap();
            let (mut x, y) = position(&mut client, &id);
            let mut reported = Vec::new();
            for speed in [25.0, 25.0, 23.0, 23.0] {
                x += speed * STEP;
                client.move_to_xy(&MoveToXY::new(&id, x, y, 90.0)).unwrap();
                client.simulation_step().unwrap();
                reported.push(client.vehicle_speed(&id).unwrap());
            }
            assert!(
                (reported[2] - want).abs() < 1e-6,
                "mode {mode}: {reported:?}"
            );
            assert!(
                (reported[3] - 23.0).abs() < 1e-6,
                "mode {mode}: {reported:?}"
            );
        }
    }

    /// The reference profile's traffic: SUMO places it, draws its classes, gives it
    /// tau 0.025, and it leaves the road at the end of the first edge.
    #[test]
    fn the_reference_traffic_is_placed_by_sumo_and_leaves_at_the_first_edge() {
        let s = Scenario::reference();
        let dir = fixture().dir.join("reference");
        let files = s
            .write_sumo_files(&dir, 3, &sumo_home().join("bin/netconvert"))
            .unwrap();
        let mut args = fixture().args(3);
        args[1] = files.config.display().to_string();
        let (_sumo, mut client) = start_with("reference", &args);
        let cavs: Vec<String> = s
            .convoy
            .slots()
            .iter()
            .map(|c| c.id.as_str().to_owned())
            .collect();
        let classes: Vec<String> = s
            .traffic
            .max_speeds
            .iter()
            .map(|[v, _]| format!("env{v}"))
            .collect();
        let (mut seen, mut farthest) = (std::collections::BTreeSet::new(), 0.0f64);
        for _ in 0..2400 {
            client.simulation_step().unwrap();
            for id in client.vehicle_ids().unwrap() {
                if cavs.contains(&id) {
                    continue;
                }
                if seen.insert(id.clone()) {
                    let tau = client.vehicle_get(&id, vehicle_var::TAU).unwrap();
                    assert_eq!(tau, Value::Double(0.025), "{id}");
                    match client.vehicle_get(&id, vehicle_var::TYPE).unwrap() {
                        Value::String(t) => assert!(classes.contains(&t), "{id}: {t}"),
                        other => panic!("{id}: type {other:?}"),
                    }
                }
                farthest = farthest.max(position(&mut client, &id).0);
            }
        }
        assert!(seen.len() >= 10, "SUMO inserted only {seen:?}");
        assert!(
            farthest <= s.road.first_edge + 0.01,
            "an environment vehicle reached x = {farthest}"
        );
        let left: Vec<String> = client
            .vehicle_ids()
            .unwrap()
            .into_iter()
            .filter(|id| !cavs.contains(id))
            .collect();
        assert!(left.is_empty(), "still on the road after 60 s: {left:?}");
    }
}
