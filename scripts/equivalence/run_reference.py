#!/usr/bin/env python3
"""A measurement harness around the authors' ConvoyLLM environment (github.com/chuduanfeng/ConvoyLLM,
`sumo/mutilEnv.py`), for `scripts/equivalence/run`: it imports their code from a checkout given with
--ref (none of it is in this project), drives their MutilEnv with scripted actions instead of the
LLM, and records, at every simulation substep, the state of every convoy vehicle as their code
holds it.

Usage (with a python that has eclipse-sumo, traci, numpy, gym and opencv-python-headless):
    python run_reference.py --ref THEIR_CHECKOUT --work WORK --task 0 --seed 1 \
        --script scripts/a_avoid_idle.jsonl --out WORK/out/a_avoid_idle.csv --steps 600

CSV row semantics (column `step` = k, 0-based):
  * Rows k = 0 .. K-1 are written from inside their write_data(), which their step loop calls
    at the START of every substep, i.e. before get_reward()/planning()/moveToXY() of that substep.
  * The values are those set by their get_state() after k+1 traci.simulationStep() calls since the
    traci.load() in reset() (one simulationStep is inside reset(), then one per substep), i.e. SUMO
    time t = (k+1) * 0.025 s.  Equivalently: after k substeps of the step loop.
  * Decision n (the n-th env.step call, n = 0,1,...) is applied by their action decoder just before
    substep k = 10 n, so the row k = 10 n already shows the target_lane/target_speed produced by that
    decision (the lane/x/y/speed are not yet affected by it).
  * One final row k = K (K = total substeps executed) is added by this harness after the loop ends
    (termination or --steps limit): it is the state after the last simulationStep+get_state, which
    their write_data never sees.  It has the same meaning (state after K+1 simulationSteps in total).
  * done/truncated reported for "step k" means their get_reward() flagged it while evaluating the
    state of row k (their loop then still plans/moves all vehicles, does one more simulationStep and
    breaks, which is why row k+1 exists as the final row).
"""
import argparse
import csv
import json
import math
import os
import sys



def find_sumo_home():
    # the eclipse-sumo wheel: <site-packages>/sumo/{bin/sumo,data,...}; do NOT `import sumo` (their
    # own package is also called `sumo` and must win on sys.path)
    import site
    for sp in sys.path + site.getsitepackages():
        cand = os.path.join(sp, "sumo")
        if os.path.isfile(os.path.join(cand, "bin", "sumo")) and os.path.isdir(os.path.join(cand, "data")):
            return cand
    raise SystemExit("eclipse-sumo wheel not found (need <site-packages>/sumo/bin/sumo)")


def load_script(path):
    actions = {}  # step -> {vehicle: action}
    if not path:
        return actions
    with open(path) as f:
        for ln, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            d = json.loads(line)
            k, v, a = int(d["step"]), str(d["vehicle"]), int(d["action"])
            if k % 10 != 0:
                raise SystemExit(f"{path}:{ln}: step {k} is not a multiple of 10 (decision_frequency)")
            if a not in (0, 1, 2, 3, 4):
                raise SystemExit(f"{path}:{ln}: bad action {a}")
            if v in actions.setdefault(k, {}):
                raise SystemExit(f"{path}:{ln}: duplicate action for {v} at step {k}")
            actions[k][v] = a
    return actions


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", required=True, help="a checkout of github.com/chuduanfeng/ConvoyLLM")
    ap.add_argument("--work", required=True, help="the work folder no_traffic.py filled")
    ap.add_argument("--task", type=int, required=True, choices=[0, 1, 2, 3])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--script", default=None, help="JSON lines {step, vehicle, action}")
    ap.add_argument("--out", required=True, help="CSV output")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--no-traffic", dest="no_traffic", action="store_true", default=True,
                   help="use configs_notraffic (default)")
    g.add_argument("--traffic", dest="no_traffic", action="store_false",
                   help="use the original configs (with their env-vehicle flow)")
    ap.add_argument("--steps", type=int, default=1200, help="max simulation substeps")
    ap.add_argument("--lead-only", action="store_true",
                    help="like run.py with all_vehicles_decision=False: scripted actions for vehicles that "
                         "are not in env.get_all_lead_cvs() are replaced by 1 (default: keep, only warn)")
    ap.add_argument("--all-vehicles-decision", action="store_true",
                    help="mimic run.py with all_vehicles_decision=True: do NOT call env.get_all_lead_cvs() before "
                         "each env.step (default: call it, as run.py does with its default config False; the call "
                         "re-runs find_neighborhoods on un-cleared neighbour lists and DOES change the dynamics)")
    ap.add_argument("--no-lc-duration", action="store_true",
                    help="EXPERIMENT ONLY: strip '--lanechange.duration 1.5' from their traci.load() call")
    ap.add_argument("--result-folder", default=None,
                    help="their result_folder (speed.txt/position_error.txt); default <out>.results/")
    args = ap.parse_args()
    REF_ROOT = os.path.abspath(args.ref)
    NOTRAFFIC_CWD = os.path.join(os.path.abspath(args.work), "cwd_notraffic")

    out = os.path.abspath(args.out)
    result_folder = os.path.abspath(args.result_folder or (os.path.splitext(out)[0] + ".results"))
    os.makedirs(result_folder, exist_ok=True)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    script = load_script(args.script and os.path.abspath(args.script))

    sumo_home = find_sumo_home()
    os.environ["SUMO_HOME"] = sumo_home
    sumo_bin_dir = os.path.join(sumo_home, "bin") + os.sep

    # their package `sumo` (sumo/mutilEnv.py) must shadow the eclipse-sumo `sumo` package
    sys.path.insert(0, REF_ROOT)
    if args.no_traffic:
        if not os.path.isdir(os.path.join(NOTRAFFIC_CWD, "configs")):
            raise SystemExit("run no_traffic.py --ref REF --work WORK first")
        os.chdir(NOTRAFFIC_CWD)
    else:
        os.chdir(REF_ROOT)
    from sumo.mutilEnv import MutilEnv  # noqa: E402
    import sumo.mutilEnv as me
    assert me.__file__.startswith(REF_ROOT), me.__file__

    class RefEnv(MutilEnv):
        """Only observes: write_data/get_reward call the originals unchanged."""

        def __init__(self, *a, **kw):
            self.k = 0            # number of write_data calls so far == index of current substep
            self.rows = []
            self.events = []      # (k, kind, vehicle, reason)
            super().__init__(*a, **kw)

        def log_rows(self, k):
            pes = self.get_position_error()
            for cv, pe in zip(self.convoy_vehicles, pes):
                self.rows.append([k, cv.id, repr(float(cv.x)), repr(float(cv.y)), cv.lane,
                                  repr(float(cv.speed)), repr(float(pe)), cv.target_lane,
                                  repr(float(cv.target_speed)), cv.state])

        def write_data(self):
            super().write_data()
            self.log_rows(self.k)
            self.k += 1

        def get_reward(self, cv):
            k = self.k - 1
            # reasons evaluated on the same state their get_reward sees (before its side effects)
            coll = []
            for n in cv.neighborhoods:
                if n is not None and abs(cv.x - n.x) <= (cv.length + n.length) / 2 \
                        and abs(cv.y - n.y) <= (cv.width + n.width) / 2:
                    coll.append(n.id)
            for ev in cv.surround_evs:
                if ev is not None and abs(cv.x - ev.x) <= (cv.length + ev.length) / 2 \
                        and abs(cv.y - ev.y) <= (cv.width + ev.width) / 2:
                    coll.append(ev.id)
            tv = self.task_vehicle
            tv_state_before = tv.state if tv is not None else None
            reward, done, truncated = super().get_reward(cv)
            if done:
                self.events.append((k, "done", cv.id, f"collision of {cv.id} with {coll[:1]}"))
            if truncated:
                reasons = []
                if cv.x < 0 or cv.x >= 980:
                    reasons.append(f"{cv.id} left the road (x={cv.x:.3f}, limit x>=980)")
                if self.task == 1 and tv is not None and tv_state_before != tv.state:
                    reasons.append(f"join complete: task vehicle {tv.id} has front/behind neighbour and all "
                                   f"|position_error|<0.01 -> {tv.id}.state set {tv_state_before}->{tv.state}")
                elif self.task == 1 and tv is not None and not (cv.x < 0 or cv.x >= 980):
                    reasons.append("join complete (all |position_error|<0.01)")
                if self.task == 2 and tv is not None and all(n is None for n in tv.neighborhoods):
                    reasons.append(f"leave complete: task vehicle {tv.id} has no neighbours -> state "
                                   f"{tv_state_before}->{tv.state}")
                if self.task == 3 and not (cv.x < 0 or cv.x >= 980):
                    reasons.append("escort formation reached: all |position_error|<0.01 and lane==desired_lane")
                self.events.append((k, "truncated", cv.id, "; ".join(reasons)))
            return reward, done, truncated

    import traci
    if args.no_lc_duration:
        _orig_load = traci.load

        def _load(a, *rest, **kw):
            a = list(a)
            i = a.index("--lanechange.duration")
            del a[i:i + 2]
            return _orig_load(a, *rest, **kw)
        traci.load = _load
    env = RefEnv(render_mode=None, sumo_home=sumo_bin_dir, task=args.task, result_folder=result_folder)
    env.reset(seed=args.seed)
    t0 = traci.simulation.getTime()
    names = [cv.id for cv in env.convoy_vehicles]
    if names != [f"veh{i}" for i in range(1, 9)]:
        print("NOTE: env.convoy_vehicles order is", names, "- actions are mapped by cv.id")
    tv = env.task_vehicle
    print(f"task={args.task} seed={args.seed} no_traffic={args.no_traffic} cwd={os.getcwd()} "
          f"sumo={sumo_bin_dir}sumo  t_after_reset={t0}")
    print("task_vehicle:", None if tv is None else f"{tv.id} state={tv.state}",
          "| desired_lanes:", {cv.id: cv.desired_lane for cv in env.convoy_vehicles},
          "| states:", {cv.id: cv.state for cv in env.convoy_vehicles})
    print("initial:", "; ".join(f"{cv.id} x={cv.x:.2f} y={cv.y:.2f} lane={cv.lane} v={cv.speed:.2f} "
                                f"tl={cv.target_lane} ts={cv.target_speed}" for cv in env.convoy_vehicles))
    env_ids = [v for v in traci.vehicle.getIDList() if v not in env.cv_names]
    print("non-convoy vehicles in SUMO after reset:", len(env_ids))

    used = set()
    status, status_step, n_dec = "steps-limit", None, 0
    while env.k < args.steps:
        k0 = env.k
        # run.py (default all_vehicles_decision=False) calls env.get_all_lead_cvs() before each decision.
        # That re-runs cv.find_neighborhoods() with all vehicles at current positions, starting from the
        # un-cleared lists built in get_state() (where vehicles later in the list still had their previous
        # substep's x/lane) -> it can add/keep neighbours, i.e. it changes the dynamics. Reproduced here.
        if args.all_vehicles_decision:
            leads = {cv.id for cv in env.convoy_vehicles}
        else:
            leads = {cv.id for cv in env.get_all_lead_cvs()}
        want = script.get(k0, {})
        used.add(k0)
        acts = []
        for cv in env.convoy_vehicles:
            a = want.get(cv.id, 1)
            if a != 1 and cv.id not in leads:
                msg = f"step {k0}: {cv.id} action {a} but {cv.id} is not a lead/task vehicle (run.py would give it 1)"
                if args.lead_only:
                    a = 1
                    msg += " -> forced to 1"
                print("WARN", msg)
            if a != 1:
                dec = env.get_avail_actions(cv, a)
                print(f"step {k0}: {cv.id} action {a} -> decoded {dec} (lane={cv.lane}, speed={cv.speed:.3f}, "
                      f"last_target_speed={cv.last_target_speed:.3f})")
            acts.append(a)
        _, _, dones, truncs, _ = env.step(acts)
        n_dec += 1
        if True in dones or True in truncs:
            status = "done(crash)" if True in dones else "truncated(success)"
            status_step = env.k - 1
            break
    # final row: state after the last simulationStep (never seen by write_data)
    env.log_rows(env.k)
    unused = sorted(set(script) - used)
    if unused:
        print("WARN script steps never reached:", unused)

    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "vehicle", "x", "y", "lane", "speed", "position_error",
                    "target_lane", "target_speed", "state"])
        w.writerows(env.rows)

    if status_step is not None:
        ev = [e for e in env.events if e[0] == status_step]
        kinds = sorted({e[1] for e in ev})
        print(f"RESULT: {status} at step {status_step} (decision {n_dec - 1}, env.step call #{n_dec}); "
              f"flags at that step: {kinds}")
        for kind in kinds:
            evk = [e for e in ev if e[1] == kind]
            print(f"  {kind} first flagged by get_reward({evk[0][2]}): {evk[0][3]}")
            print(f"  {kind} flagged for vehicles: {[e[2] for e in evk]}")
    else:
        print(f"RESULT: neither done nor truncated within --steps {args.steps} ({n_dec} decisions)")
    print(f"wrote {len(env.rows)} rows ({env.k + 1} steps 0..{env.k}) to {out}")
    env.close()


if __name__ == "__main__":
    main()
