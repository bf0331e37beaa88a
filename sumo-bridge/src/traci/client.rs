//! [`Client`]: one blocking TCP connection to SUMO.
//!
//! Each call builds one message in a reused [`Writer`], sends it, reads exactly one reply
//! message into a reused buffer and parses the statuses in order. A transport error
//! (timeout, closed socket, truncated message) leaves the byte stream out of sync, so the
//! client refuses further calls with [`TraciError::Unusable`]; a non-OK status does not.

use std::fmt;
use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use super::codec::{map_io, read_message, Reader, Writer};
use super::constants::{
    cmd, sim_var, simulation, vehicle, vehicle_var, INVALID_DOUBLE, MIN_API_VERSION,
    TESTED_API_VERSION,
};
use super::subscription::{parse_step_results, SubscriptionResult};
use super::value::{Color, Value};
use super::{Result, TraciError};

/// Default read and write timeout of a [`Client`].
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(30);

/// A vehicle moveToXY (vehicle set 0xB4): place `vehicle` at (x, y).
#[derive(Debug, Clone, PartialEq)]
pub struct MoveToXY {
    /// Vehicle id.
    pub vehicle: String,
    /// Edge hint ("" = any).
    pub edge: String,
    /// Lane index hint.
    pub lane: i32,
    /// Target x of the front bumper, m.
    pub x: f64,
    /// Target y of the front bumper, m.
    pub y: f64,
    /// Heading in degrees (0 = north, clockwise); [`INVALID_DOUBLE`] = natural.
    pub angle: f64,
    /// 1: the closest position on the vehicle's route; 0: any edge, the route becomes that
    /// edge; 2: exactly (x, y), even off the road network.
    pub keep_route: i8,
    /// How far from the road a position may be mapped onto it, m.
    pub match_threshold: f64,
}

impl MoveToXY {
    /// Move `vehicle` to (x, y) at `angle`, with keepRoute 2 and Python's default
    /// matchThreshold of 100 m.
    pub fn new(vehicle: impl Into<String>, x: f64, y: f64, angle: f64) -> Self {
        MoveToXY {
            vehicle: vehicle.into(),
            edge: String::new(),
            lane: 0,
            x,
            y,
            angle,
            keep_route: 2,
            match_threshold: 100.0,
        }
    }

    /// Append this command (header included) to `w`.
    pub fn write_command(&self, w: &mut Writer) {
        w.command(vehicle::SET, |w| {
            w.u8(vehicle_var::MOVE_TO_XY)
                .string(&self.vehicle)
                .compound(7)
                .typed_string(&self.edge)
                .typed_i32(self.lane)
                .typed_f64(self.x)
                .typed_f64(self.y)
                .typed_f64(self.angle)
                .typed_i8(self.keep_route)
                .typed_f64(self.match_threshold);
        });
    }
}

/// A TraCI connection. Not thread-safe by design: one owner drives the lockstep loop.
pub struct Client {
    stream: TcpStream,
    out: Writer,
    reply: Vec<u8>,
    broken: Option<String>,
}

impl fmt::Debug for Client {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Client")
            .field("peer", &self.stream.peer_addr().ok())
            .field("broken", &self.broken)
            .finish_non_exhaustive()
    }
}

impl Client {
    /// Connect once to `addr` (no retry), with `timeout` for the TCP handshake.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Client> {
        let stream = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|e| TraciError::io(format!("connecting to SUMO at {addr}"), e))?;
        Client::from_stream(stream)
    }

    /// Wrap a connected stream: TCP_NODELAY, [`DEFAULT_TIMEOUT`] for reads and writes.
    pub fn from_stream(stream: TcpStream) -> Result<Client> {
        stream
            .set_nodelay(true)
            .map_err(|e| TraciError::io("setting TCP_NODELAY", e))?;
        let mut client = Client {
            stream,
            out: Writer::with_capacity(1024),
            reply: Vec::with_capacity(4096),
            broken: None,
        };
        client.set_timeouts(DEFAULT_TIMEOUT, DEFAULT_TIMEOUT)?;
        Ok(client)
    }

    /// Set the socket read and write timeouts (both must be non-zero: no call may hang).
    pub fn set_timeouts(&mut self, read: Duration, write: Duration) -> Result<()> {
        self.stream
            .set_read_timeout(Some(read))
            .map_err(|e| TraciError::io(format!("setting read timeout {read:?}"), e))?;
        self.stream
            .set_write_timeout(Some(write))
            .map_err(|e| TraciError::io(format!("setting write timeout {write:?}"), e))
    }

    /// The peer's address.
    pub fn peer_addr(&self) -> Result<SocketAddr> {
        self.stream
            .peer_addr()
            .map_err(|e| TraciError::io("reading the peer address", e))
    }

    /// Send one message built by `build` and read the reply into `self.reply`.
    fn request(&mut self, build: impl FnOnce(&mut Writer)) -> Result<Reader<'_>> {
        if let Some(cause) = &self.broken {
            return Err(TraciError::Unusable {
                cause: cause.clone(),
            });
        }
        self.out.clear();
        let start = self.out.begin_message();
        build(&mut self.out);
        self.out.finish_message(start)?;
        let sent = self
            .stream
            .write_all(self.out.as_bytes())
            .map_err(|e| map_io(e, "sending a TraCI message"));
        if let Err(e) = sent.and_then(|()| read_message(&mut self.stream, &mut self.reply)) {
            self.broken = Some(e.to_string());
            return Err(e);
        }
        Ok(Reader::new(&self.reply))
    }

    /// Send one command with content written by `body`; check its status only.
    fn command_status(
        &mut self,
        id: u8,
        object: &str,
        body: impl FnOnce(&mut Writer),
    ) -> Result<()> {
        let mut r = self.request(|w| {
            w.command(id, body);
        })?;
        r.status()?.check(id, object)
    }

    /// getVersion: (TraCI API, SUMO version string). Refuses API < 20, warns below 22.
    pub fn get_version(&mut self) -> Result<(i32, String)> {
        let mut r = self.request(|w| {
            w.command(cmd::GET_VERSION, |_| {});
        })?;
        r.status()?.check(cmd::GET_VERSION, "")?;
        let (id, mut body) = r.command()?;
        if id != cmd::GET_VERSION {
            return Err(TraciError::Malformed(format!(
                "getVersion answered with result id 0x{id:02x}"
            )));
        }
        let api = body.i32()?;
        let version = body.string_owned()?;
        if api < MIN_API_VERSION {
            return Err(TraciError::Malformed(format!(
                "{version} speaks TraCI API {api}; at least {MIN_API_VERSION} is needed"
            )));
        }
        if api < TESTED_API_VERSION {
            tracing::warn!(api, %version, tested = TESTED_API_VERSION, "old TraCI API");
        }
        Ok((api, version))
    }

    /// setOrder: mandatory first command when SUMO runs with `--num-clients` ≥ 2.
    pub fn set_order(&mut self, order: i32) -> Result<()> {
        self.command_status(cmd::SET_ORDER, "", |w| {
            w.i32(order);
        })
    }

    /// One simulation step; returns the subscription blocks of that step.
    pub fn simulation_step(&mut self) -> Result<Vec<SubscriptionResult>> {
        self.step_with(&[])
    }

    /// All `moves` and one simulationStep in ONE message, statuses checked in order.
    /// After a non-OK status the rest of the reply is dropped and the error names the
    /// command and vehicle (SUMO may still have run the step: check `time()`).
    pub fn step_with(&mut self, moves: &[MoveToXY]) -> Result<Vec<SubscriptionResult>> {
        let mut r = self.request(|w| {
            for m in moves {
                m.write_command(w);
            }
            w.command(cmd::SIM_STEP, |w| {
                w.f64(0.0);
            });
        })?;
        for m in moves {
            r.status()?.check(vehicle::SET, &m.vehicle)?;
        }
        r.status()?.check(cmd::SIM_STEP, "")?;
        parse_step_results(&mut r)
    }

    /// Get variable `var` of object `id` in the domain whose get command is `get_cmd`.
    pub fn get(&mut self, get_cmd: u8, var: u8, id: &str) -> Result<Value> {
        self.get_inner(get_cmd, var, id, None)
    }

    /// Like [`Client::get`], with a typed parameter after the object id.
    pub fn get_with(&mut self, get_cmd: u8, var: u8, id: &str, param: &Value) -> Result<Value> {
        self.get_inner(get_cmd, var, id, Some(param))
    }

    fn get_inner(
        &mut self,
        get_cmd: u8,
        var: u8,
        id: &str,
        param: Option<&Value>,
    ) -> Result<Value> {
        let mut r = self.request(|w| {
            w.command(get_cmd, |w| {
                w.u8(var).string(id);
                if let Some(p) = param {
                    w.value(p);
                }
            });
        })?;
        r.status()?.check(get_cmd, id)?;
        let (resp, mut body) = r.command()?;
        let rvar = body.u8()?;
        let rid = body.string()?;
        if resp != get_cmd.wrapping_add(0x10) || rvar != var || rid != id {
            return Err(TraciError::Malformed(format!(
                "get 0x{get_cmd:02x}/0x{var:02x} {id:?} answered by 0x{resp:02x}/0x{rvar:02x} {rid:?}"
            )));
        }
        body.value()
    }

    /// Set variable `var` of object `id` in the domain whose set command is `set_cmd`.
    pub fn set(&mut self, set_cmd: u8, var: u8, id: &str, value: &Value) -> Result<()> {
        self.command_status(set_cmd, id, |w| {
            w.u8(var).string(id).value(value);
        })
    }

    /// A vehicle variable.
    pub fn vehicle_get(&mut self, id: &str, var: u8) -> Result<Value> {
        self.get(vehicle::GET, var, id)
    }

    /// A simulation variable.
    pub fn simulation_get(&mut self, var: u8) -> Result<Value> {
        self.get(simulation::GET, var, "")
    }

    /// Ids of the vehicles in the network.
    pub fn vehicle_ids(&mut self) -> Result<Vec<String>> {
        self.vehicle_get("", vehicle_var::ID_LIST)?
            .into_string_list()
    }

    /// Vehicles in the network plus those waiting to depart (0 = the run is over).
    pub fn min_expected(&mut self) -> Result<i32> {
        self.simulation_get(sim_var::MIN_EXPECTED)?.as_i32()
    }

    /// Simulation time, s.
    pub fn time(&mut self) -> Result<f64> {
        self.simulation_get(sim_var::TIME)?.as_f64()
    }

    /// Step length, s.
    pub fn delta_t(&mut self) -> Result<f64> {
        self.simulation_get(sim_var::DELTA_T)?.as_f64()
    }

    /// Vehicles that departed in the last step.
    pub fn departed_ids(&mut self) -> Result<Vec<String>> {
        self.simulation_get(sim_var::DEPARTED_IDS)?
            .into_string_list()
    }

    /// Vehicles that arrived in the last step.
    pub fn arrived_ids(&mut self) -> Result<Vec<String>> {
        self.simulation_get(sim_var::ARRIVED_IDS)?
            .into_string_list()
    }

    /// Vehicles in a collision in the last step.
    pub fn colliding_ids(&mut self) -> Result<Vec<String>> {
        self.simulation_get(sim_var::COLLIDING_IDS)?
            .into_string_list()
    }

    /// Front bumper position (x, y), m.
    pub fn vehicle_position(&mut self, id: &str) -> Result<(f64, f64)> {
        self.vehicle_get(id, vehicle_var::POSITION)?.as_position2d()
    }

    /// Speed, m/s.
    pub fn vehicle_speed(&mut self, id: &str) -> Result<f64> {
        self.vehicle_get(id, vehicle_var::SPEED)?.as_f64()
    }

    /// Heading, degrees (0 = north, clockwise).
    pub fn vehicle_angle(&mut self, id: &str) -> Result<f64> {
        self.vehicle_get(id, vehicle_var::ANGLE)?.as_f64()
    }

    /// Length, m.
    pub fn vehicle_length(&mut self, id: &str) -> Result<f64> {
        self.vehicle_get(id, vehicle_var::LENGTH)?.as_f64()
    }

    /// Width, m.
    pub fn vehicle_width(&mut self, id: &str) -> Result<f64> {
        self.vehicle_get(id, vehicle_var::WIDTH)?.as_f64()
    }

    /// Lane index (0 = rightmost).
    pub fn vehicle_lane_index(&mut self, id: &str) -> Result<i32> {
        self.vehicle_get(id, vehicle_var::LANE_INDEX)?.as_i32()
    }

    /// A vehicle variable.
    pub fn vehicle_set(&mut self, id: &str, var: u8, value: &Value) -> Result<()> {
        self.set(vehicle::SET, var, id, value)
    }

    /// setSpeed (−1 hands control back to SUMO).
    pub fn set_speed(&mut self, id: &str, speed: f64) -> Result<()> {
        self.command_status(vehicle::SET, id, |w| {
            w.u8(vehicle_var::SPEED).string(id).typed_f64(speed);
        })
    }

    /// setSpeedMode (bit set, 31 = all checks).
    pub fn set_speed_mode(&mut self, id: &str, mode: i32) -> Result<()> {
        self.command_status(vehicle::SET, id, |w| {
            w.u8(vehicle_var::SPEED_MODE).string(id).typed_i32(mode);
        })
    }

    /// setLaneChangeMode (bit set).
    pub fn set_lane_change_mode(&mut self, id: &str, mode: i32) -> Result<()> {
        self.command_status(vehicle::SET, id, |w| {
            w.u8(vehicle_var::LANE_CHANGE_MODE)
                .string(id)
                .typed_i32(mode);
        })
    }

    /// setColor.
    pub fn set_color(&mut self, id: &str, color: Color) -> Result<()> {
        self.command_status(vehicle::SET, id, |w| {
            w.u8(vehicle_var::COLOR).string(id).typed_color(color);
        })
    }

    /// moveToXY as its own message (it takes effect in the next step).
    pub fn move_to_xy(&mut self, m: &MoveToXY) -> Result<()> {
        let mut r = self.request(|w| m.write_command(w))?;
        r.status()?.check(vehicle::SET, &m.vehicle)
    }

    /// Variable subscription `sub_cmd` (e.g. 0xD4) on `id`, always (begin = end =
    /// INVALID_DOUBLE). Returns the immediate response block.
    pub fn subscribe(&mut self, sub_cmd: u8, id: &str, vars: &[u8]) -> Result<SubscriptionResult> {
        if vars.is_empty() {
            return Err(TraciError::Malformed(
                "subscribe with no variables: use unsubscribe".to_owned(),
            ));
        }
        let n = var_count(vars)?;
        let mut r = self.request(|w| {
            w.command(sub_cmd, |w| {
                w.f64(INVALID_DOUBLE)
                    .f64(INVALID_DOUBLE)
                    .string(id)
                    .u8(n)
                    .bytes(vars);
            });
        })?;
        r.status()?.check(sub_cmd, id)?;
        let block = r.subscription()?;
        check_block(&block, sub_cmd, id)?;
        Ok(block)
    }

    /// Drop the variable subscription `sub_cmd` on `id` (n = 0).
    pub fn unsubscribe(&mut self, sub_cmd: u8, id: &str) -> Result<()> {
        self.command_status(sub_cmd, id, |w| {
            w.f64(INVALID_DOUBLE).f64(INVALID_DOUBLE).string(id).u8(0);
        })
    }

    /// Context subscription `sub_cmd` (e.g. 0x84) around `ego`: objects of `domain`
    /// (e.g. 0xA4) within `range` m. Returns the immediate response block.
    pub fn subscribe_context(
        &mut self,
        sub_cmd: u8,
        ego: &str,
        domain: u8,
        range: f64,
        vars: &[u8],
    ) -> Result<SubscriptionResult> {
        let n = var_count(vars)?;
        let mut r = self.request(|w| {
            w.command(sub_cmd, |w| {
                w.f64(INVALID_DOUBLE)
                    .f64(INVALID_DOUBLE)
                    .string(ego)
                    .u8(domain)
                    .f64(range)
                    .u8(n)
                    .bytes(vars);
            });
        })?;
        r.status()?.check(sub_cmd, ego)?;
        let block = r.subscription()?;
        check_block(&block, sub_cmd, ego)?;
        Ok(block)
    }

    /// Subscribes `vars` of every vehicle of `ids` (0xD4) in ONE message and, for each
    /// with a speed mode, hands its lane changes to us (lane change mode 0) and sets that
    /// speed mode (0: SUMO checks nothing of what we command), in that order. Returns the
    /// immediate blocks in the order of `ids`. The vehicles a step inserted thus cost one
    /// round trip, not three each.
    pub fn adopt_vehicles(
        &mut self,
        ids: &[(&str, Option<i32>)],
        vars: &[u8],
    ) -> Result<Vec<SubscriptionResult>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        if vars.is_empty() {
            return Err(TraciError::Malformed(
                "subscribe with no variables: use unsubscribe".to_owned(),
            ));
        }
        let n = var_count(vars)?;
        let mut r = self.request(|w| {
            for (id, speed_mode) in ids {
                w.command(vehicle::SUBSCRIBE, |w| {
                    w.f64(INVALID_DOUBLE)
                        .f64(INVALID_DOUBLE)
                        .string(id)
                        .u8(n)
                        .bytes(vars);
                });
                if let Some(mode) = *speed_mode {
                    w.command(vehicle::SET, |w| {
                        w.u8(vehicle_var::LANE_CHANGE_MODE).string(id).typed_i32(0);
                    });
                    w.command(vehicle::SET, |w| {
                        w.u8(vehicle_var::SPEED_MODE).string(id).typed_i32(mode);
                    });
                }
            }
        })?;
        let mut blocks = Vec::with_capacity(ids.len());
        for (id, speed_mode) in ids {
            r.status()?.check(vehicle::SUBSCRIBE, id)?;
            let block = r.subscription()?;
            check_block(&block, vehicle::SUBSCRIBE, id)?;
            blocks.push(block);
            if speed_mode.is_some() {
                r.status()?.check(vehicle::SET, id)?;
                r.status()?.check(vehicle::SET, id)?;
            }
        }
        Ok(blocks)
    }

    /// Subscribe to vehicle variables (0xD4).
    pub fn subscribe_vehicle(&mut self, id: &str, vars: &[u8]) -> Result<SubscriptionResult> {
        self.subscribe(vehicle::SUBSCRIBE, id, vars)
    }

    /// Drop the vehicle subscription on `id`.
    pub fn unsubscribe_vehicle(&mut self, id: &str) -> Result<()> {
        self.unsubscribe(vehicle::SUBSCRIBE, id)
    }

    /// Subscribe to simulation variables (0xDB on object "").
    pub fn subscribe_simulation(&mut self, vars: &[u8]) -> Result<SubscriptionResult> {
        self.subscribe(simulation::SUBSCRIBE, "", vars)
    }

    /// Drop the simulation subscription.
    pub fn unsubscribe_simulation(&mut self) -> Result<()> {
        self.unsubscribe(simulation::SUBSCRIBE, "")
    }

    /// Reload the simulation with `args` (no binary, no `--remote-port`). Time resets and
    /// every subscription is gone. Bad arguments still answer OK, then SUMO quits: the
    /// next call fails.
    pub fn load(&mut self, args: &[String]) -> Result<()> {
        self.command_status(cmd::LOAD, "", |w| {
            w.typed_string_list(args);
        })
    }

    /// Send close (0x7F) and read its status; SUMO then exits 0. A socket that is already
    /// closed, or closes instead of answering, is not an error. The client is unusable
    /// afterwards.
    pub fn close(&mut self) -> Result<()> {
        let result = if self.broken.is_some() {
            Ok(())
        } else {
            match self.command_status(cmd::CLOSE, "", |_| {}) {
                Err(TraciError::Closed) => Ok(()),
                other => other,
            }
        };
        // Ignored: the peer may have closed its end already.
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
        self.broken = Some("close() was called".to_owned());
        result
    }
}

fn var_count(vars: &[u8]) -> Result<u8> {
    u8::try_from(vars.len()).map_err(|_| TraciError::Oversized {
        len: vars.len() as i64,
        max: 255,
    })
}

fn check_block(block: &SubscriptionResult, sub_cmd: u8, id: &str) -> Result<()> {
    if block.response_id != sub_cmd.wrapping_add(0x10) || block.object_id != id {
        return Err(TraciError::Malformed(format!(
            "subscription 0x{sub_cmd:02x} {id:?} answered by 0x{:02x} {:?}",
            block.response_id, block.object_id
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
