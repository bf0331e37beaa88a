//! Real time (`--realtime`): the backend on a thread of its own ([`Pipelined`]), so that
//! a model's answer never holds a step. A decision step hands the scene to the worker
//! and the CAV plans on with its present targets; the answer is applied at the step it
//! lands (the shield judges it against that step's scene), its age in steps logged. At
//! most one request is outstanding: a decision step that finds one still running asks
//! nothing and counts an overrun.

use crate::neighbours::Neighbours;
use crate::params::Params;
use crate::peers::Peer;
use crate::policy::{Backend, Decision, Scene};
use crate::reasoning::model::ExampleSource;
use convoy_proto::{Assignment, Lane, RoadInfo, VehicleState};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// A [`Scene`] that owns what it describes, to cross to the worker.
#[derive(Debug, Clone)]
pub struct OwnedScene {
    pub step: u64,
    pub ego: VehicleState,
    pub speed: f64,
    pub lane: Lane,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub changing_lanes: bool,
    pub road: RoadInfo,
    pub env: Vec<VehicleState>,
    pub neighbours: Neighbours,
    pub peers: Vec<Peer>,
    pub assignment: Assignment,
    pub params: Params,
}

impl OwnedScene {
    pub fn of(s: &Scene<'_>) -> Self {
        Self {
            step: s.step,
            ego: s.ego.clone(),
            speed: s.speed,
            lane: s.lane,
            target_lane: s.target_lane,
            target_speed: s.target_speed,
            changing_lanes: s.changing_lanes,
            road: s.road.clone(),
            env: s.env.to_vec(),
            neighbours: s.neighbours.clone(),
            peers: s.peers.to_vec(),
            assignment: s.assignment.clone(),
            params: s.params.clone(),
        }
    }

    pub fn scene(&self) -> Scene<'_> {
        Scene {
            step: self.step,
            ego: &self.ego,
            speed: self.speed,
            lane: self.lane,
            target_lane: self.target_lane,
            target_speed: self.target_speed,
            changing_lanes: self.changing_lanes,
            road: &self.road,
            env: &self.env,
            neighbours: &self.neighbours,
            peers: &self.peers,
            assignment: &self.assignment,
            params: &self.params,
        }
    }
}

enum Job {
    Fleet(usize),
    Examples(Box<dyn ExampleSource>),
    Decide(Box<OwnedScene>),
}

/// Why [`Pipelined::spawn`] failed.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError<E: std::error::Error + 'static> {
    #[error("cannot start the decision thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error(transparent)]
    Backend(E),
}

/// A decision the worker finished: the step it was asked at, and how long it took.
struct Answer {
    asked: u64,
    decision: Decision,
    took: Duration,
}

/// A backend on its own thread (built there: a local model's context stays on the
/// thread that made it).
pub struct Pipelined {
    name: String,
    jobs: mpsc::Sender<Job>,
    answers: mpsc::Receiver<Answer>,
    /// The step of the request in flight.
    outstanding: Option<u64>,
    landed: Option<Answer>,
    overruns: u64,
}

impl std::fmt::Debug for Pipelined {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipelined")
            .field("name", &self.name)
            .field("outstanding", &self.outstanding)
            .field("overruns", &self.overruns)
            .finish()
    }
}

impl Pipelined {
    /// Starts the worker, which builds its backend with `make`; its error, if any, is
    /// returned here.
    pub fn spawn<E, F>(make: F) -> Result<Self, PipelineError<E>>
    where
        E: std::error::Error + Send + 'static,
        F: FnOnce() -> Result<Box<dyn Backend>, E> + Send + 'static,
    {
        let (jobs, job_rx) = mpsc::channel::<Job>();
        let (answer_tx, answers) = mpsc::channel::<Answer>();
        let (ready_tx, ready) = mpsc::channel::<Result<String, E>>();
        std::thread::Builder::new()
            .name("decisions".into())
            .spawn(move || {
                let mut backend = match make() {
                    Ok(b) => b,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(backend.name().to_owned()));
                for job in job_rx {
                    match job {
                        Job::Fleet(cavs) => backend.on_fleet(cavs),
                        Job::Examples(source) => backend.use_examples(source),
                        Job::Decide(owned) => {
                            let start = Instant::now();
                            let decision = backend.decide(&owned.scene());
                            let answer = Answer {
                                asked: owned.step,
                                decision,
                                took: start.elapsed(),
                            };
                            if answer_tx.send(answer).is_err() {
                                return;
                            }
                        }
                    }
                }
            })
            .map_err(PipelineError::Thread)?;
        let name = match ready.recv() {
            Ok(Ok(name)) => name,
            Ok(Err(e)) => return Err(PipelineError::Backend(e)),
            Err(_) => "(decision thread died)".to_owned(),
        };
        Ok(Self {
            name,
            jobs,
            answers,
            outstanding: None,
            landed: None,
            overruns: 0,
        })
    }

    fn pull(&mut self) {
        if self.landed.is_none() {
            if let Ok(a) = self.answers.try_recv() {
                self.outstanding = None;
                self.landed = Some(a);
            }
        }
    }
}

impl Backend for Pipelined {
    fn name(&self) -> &str {
        &self.name
    }

    /// Asked directly (not through [`Backend::poll`]): the answer that landed, else the
    /// one in flight, else one for `scene`, waited for.
    fn decide(&mut self, scene: &Scene<'_>) -> Decision {
        self.pull();
        if self.landed.is_none()
            && self.outstanding.is_none()
            && self
                .jobs
                .send(Job::Decide(Box::new(OwnedScene::of(scene))))
                .is_ok()
        {
            self.outstanding = Some(scene.step);
        }
        if self.landed.is_none() {
            if let Ok(a) = self.answers.recv() {
                self.outstanding = None;
                self.landed = Some(a);
            }
        }
        match self.landed.take() {
            Some(a) => {
                let mut d = a.decision;
                d.trace.age_steps = scene.step.saturating_sub(a.asked);
                d.trace.took = Some(a.took);
                d
            }
            None => Decision::answer(convoy_proto::Action::Idle, "The decision thread is gone."),
        }
    }

    fn on_fleet(&mut self, cavs: usize) {
        let _ = self.jobs.send(Job::Fleet(cavs));
    }

    fn use_examples(&mut self, source: Box<dyn ExampleSource>) {
        let _ = self.jobs.send(Job::Examples(source));
    }

    fn landed(&mut self) -> bool {
        self.pull();
        self.landed.is_some()
    }

    fn poll(&mut self, scene: &Scene<'_>, ask: bool) -> Option<Decision> {
        self.pull();
        let landed = self.landed.take();
        if ask {
            if self.outstanding.is_some() {
                self.overruns += 1;
            } else if self
                .jobs
                .send(Job::Decide(Box::new(OwnedScene::of(scene))))
                .is_ok()
            {
                self.outstanding = Some(scene.step);
            }
        }
        landed.map(|a| {
            let mut d = a.decision;
            d.trace.age_steps = scene.step.saturating_sub(a.asked);
            d.trace.took = Some(a.took);
            d
        })
    }

    fn overruns(&self) -> u64 {
        self.overruns
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::peers::fixtures::{road, vehicle};
    use convoy_proto::Action;

    /// Answers ACCELERATE after `delay`.
    struct Slow(Duration);

    impl Backend for Slow {
        fn name(&self) -> &str {
            "slow"
        }
        fn decide(&mut self, _: &Scene<'_>) -> Decision {
            std::thread::sleep(self.0);
            Decision::answer(Action::Accelerate, "slowly")
        }
    }

    #[test]
    fn answers_land_later_and_overruns_are_counted() {
        let mut p = Pipelined::spawn(|| {
            Ok::<_, std::io::Error>(Box::new(Slow(Duration::from_millis(100))) as Box<dyn Backend>)
        })
        .unwrap();
        assert_eq!(p.name(), "slow");
        let ego = vehicle("veh1", 100.0, 1, 25.0);
        let (road, params, nb) = (road(), Params::default(), Neighbours::default());
        let at = |step| OwnedScene {
            step,
            ego: ego.clone(),
            speed: 25.0,
            lane: 1,
            target_lane: 1,
            target_speed: 25.0,
            changing_lanes: false,
            road: road.clone(),
            env: Vec::new(),
            neighbours: nb.clone(),
            peers: Vec::new(),
            assignment: Assignment::AVOID,
            params: params.clone(),
        };
        assert!(
            p.poll(&at(0).scene(), true).is_none(),
            "asked, not answered yet"
        );
        assert!(
            p.poll(&at(10).scene(), true).is_none(),
            "still running: an overrun"
        );
        assert_eq!(p.overruns(), 1);
        std::thread::sleep(Duration::from_millis(300));
        assert!(p.landed());
        let d = p.poll(&at(13).scene(), false).expect("landed");
        assert_eq!((d.action, d.trace.age_steps), (Action::Accelerate, 13));
        assert!(d
            .trace
            .took
            .is_some_and(|t| t >= Duration::from_millis(100)));
        assert!(!p.landed());
        // The blocking path waits, and leaves nothing in flight.
        let d = p.decide(&at(20).scene());
        assert_eq!(d.trace.age_steps, 0);
        assert!(p.poll(&at(30).scene(), true).is_none());
        assert_eq!(p.overruns(), 1, "nothing was left running");
    }

    #[test]
    fn a_backend_that_cannot_be_built_is_an_error_at_spawn() {
        let r = Pipelined::spawn(|| Err::<Box<dyn Backend>, _>(std::io::Error::other("no model")));
        assert_eq!(r.err().map(|e| e.to_string()), Some("no model".to_owned()));
    }
}
