//! The batched env: sub-env i equals a single Env with the same seed and actions,
//! for any thread count and autoreset mode; errors and worker panics are reported.

mod common;

use common::Mix;
use nalgebra::Vector3;
use scara_fault::{Action, Autoreset, BatchEnv, Env, EnvConfig, ResetFaults, Role};

fn action(role: Role, i: usize, t: usize) -> Action {
    match role {
        Role::Supervisor => Action::Engage((i + t) % 37 == 0 || t > 40),
        Role::Controller => Action::Correction(Vector3::new(0.1 * ((i + t) as f64).sin(), -0.05, 0.02)),
        Role::Isolator => Action::Isolate([t > 30, (i + t) % 7 == 0, t > 50]),
    }
}

/// Reference: a single Env per sub-env, reset without a seed after each episode end.
fn run_single(cfg: EnvConfig, seed: u64, i: usize, steps: usize, max_steps: u64, mode: Autoreset) -> Vec<u64> {
    let d = cfg.obs_dim();
    let mut env = Env::new(cfg).unwrap();
    env.reset(Some(seed + i as u64), None, None).unwrap();
    let mut obs = vec![0.0; d];
    let mut trace = Vec::new();
    let mut pending = false;
    for t in 0..steps {
        let (rew, done) = if pending && mode == Autoreset::NextStep {
            env.reset(None, None, None).unwrap();
            pending = false;
            env.write_obs(&mut obs);
            (0.0, false)
        } else {
            let out = env.step(action(cfg.role, i, t)).unwrap();
            env.write_obs(&mut obs);
            let done = out.termination.is_some() || env.episode_steps() >= max_steps;
            if done && mode == Autoreset::SameStep {
                env.reset(None, None, None).unwrap();
                env.write_obs(&mut obs);
            } else if done {
                pending = true;
            }
            (out.reward.total(), done)
        };
        trace.extend(obs.iter().map(|x| x.to_bits()));
        trace.push(rew.to_bits());
        trace.push(done as u64);
    }
    trace
}

#[allow(clippy::too_many_arguments)]
fn run_batch(
    cfg: EnvConfig,
    n: usize,
    threads: usize,
    seed: u64,
    steps: usize,
    max_steps: u64,
    mode: Autoreset,
    lanes: bool,
) -> Vec<Vec<u64>> {
    let d = cfg.obs_dim();
    let mut b = BatchEnv::new(cfg, n, threads, max_steps, mode).unwrap();
    b.set_lanes(lanes);
    assert_eq!(b.threads(), threads.min(n));
    let seeds: Vec<u64> = (0..n as u64).map(|i| seed + i).collect();
    b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
    let mut traces = vec![Vec::new(); n];
    let w = cfg.role.action_space().width();
    let mut acts = vec![0.0; w * n];
    for t in 0..steps {
        for i in 0..n {
            let (v, k) = action(cfg.role, i, t).to_values();
            acts[w * i..w * (i + 1)].copy_from_slice(&v[..k]);
        }
        b.step(&acts).unwrap();
        let out = b.outputs();
        for (i, tr) in traces.iter_mut().enumerate() {
            tr.extend(out.obs[i * d..(i + 1) * d].iter().map(|x| x.to_bits()));
            tr.push(out.reward[i].to_bits());
            tr.push((out.terminated[i] || out.truncated[i]) as u64);
        }
    }
    traces
}

#[test]
fn sub_envs_match_single_envs_for_any_thread_count() {
    for role in [Role::Supervisor, Role::Controller, Role::Isolator] {
        for mode in [Autoreset::NextStep, Autoreset::SameStep] {
            let cfg = EnvConfig { role, ..Default::default() };
            let (n, steps, max_steps) = (41, 70, 25);
            let singles: Vec<_> = (0..n).map(|i| run_single(cfg, 100, i, steps, max_steps, mode)).collect();
            for (threads, lanes) in [(1, true), (2, true), (3, true), (1, false), (2, false)] {
                let batch = run_batch(cfg, n, threads, 100, steps, max_steps, mode, lanes);
                for i in 0..n {
                    assert!(
                        batch[i] == singles[i],
                        "{role:?} {mode:?} threads={threads} lanes={lanes}: sub-env {i} differs"
                    );
                }
            }
        }
    }
}

#[test]
fn measurement_observations_match_single_envs_and_leave_the_episodes_alone() {
    use scara_fault::Observation;
    for role in [Role::Supervisor, Role::Controller, Role::Isolator] {
        let cfg = EnvConfig { role, observation: Observation::Measurements, ..Default::default() };
        let (n, steps, max_steps) = (9, 60, 25);
        let batch = run_batch(cfg, n, 2, 300, steps, max_steps, Autoreset::NextStep, true);
        let diag = run_batch(
            EnvConfig { observation: Observation::Diagnostic, ..cfg },
            n,
            2,
            300,
            steps,
            max_steps,
            Autoreset::NextStep,
            true,
        );
        let (d, dd) = (cfg.obs_dim(), role.obs_dim());
        assert!(d < dd, "{role:?}: the measurement observation is the smaller one");
        for i in 0..n {
            assert!(
                batch[i] == run_single(cfg, 300, i, steps, max_steps, Autoreset::NextStep),
                "{role:?}: sub-env {i}"
            );
            // The same rewards and episode ends: only what the agent reads differs.
            let tail = |tr: &[u64], w: usize| tr.chunks(w + 2).map(|c| (c[w], c[w + 1])).collect::<Vec<_>>();
            assert_eq!(tail(&batch[i], d), tail(&diag[i], dd), "{role:?}: sub-env {i}'s rewards");
        }
    }
}

#[test]
fn plants_in_simd_lanes_give_the_bits_of_the_scalar_plant_through_whole_faulty_episodes() {
    // Long episodes, so that the sampled faults (component faults among them: their
    // forces enter the lane step from the scalar code) start inside them.
    let cfg = EnvConfig::default();
    let (n, steps) = (13, 400);
    let on = run_batch(cfg, n, 1, 7, steps, 10_000, Autoreset::NextStep, true);
    let off = run_batch(cfg, n, 1, 7, steps, 10_000, Autoreset::NextStep, false);
    for i in 0..n {
        assert!(on[i] == off[i], "sub-env {i} differs with lanes on and off");
    }
    for i in [0, 5, 12] {
        assert!(
            on[i] == run_single(cfg, 7, i, steps, 10_000, Autoreset::NextStep),
            "sub-env {i} differs from its single env"
        );
    }
}

#[test]
fn reset_mask_resets_only_selected_sub_envs() {
    let cfg = EnvConfig::default();
    let d = cfg.role.obs_dim();
    let mut b = BatchEnv::new(cfg, 4, 1, 0, Autoreset::Disabled).unwrap();
    b.reset(Some(&[1, 2, 3, 4]), None, ResetFaults::Sample, None).unwrap();
    b.step(&[0.0; 4]).unwrap();
    let before = b.outputs().obs.clone();
    b.reset(Some(&[9, 9, 9, 9]), Some(&[false, true, false, false]), ResetFaults::Sample, None).unwrap();
    let out = b.outputs();
    assert_eq!(before[..d], out.obs[..d]);
    assert_ne!(before[d..2 * d], out.obs[d..2 * d]);
    assert_eq!(before[2 * d..], out.obs[2 * d..]);
    assert_eq!(b.env(1).unwrap().episode_steps(), 0);
    assert_eq!(b.env(0).unwrap().episode_steps(), 1);
}

#[test]
fn bad_batches_are_errors() {
    let cfg = EnvConfig::default();
    assert!(BatchEnv::new(cfg, 0, 1, 0, Autoreset::NextStep).unwrap_err().to_string().contains("num_envs"));
    assert!(BatchEnv::new(cfg, 2, 0, 0, Autoreset::NextStep).unwrap_err().to_string().contains("num_threads"));
    let mut b = BatchEnv::new(cfg, 3, 1, 0, Autoreset::NextStep).unwrap();
    let e = b.step(&[0.0, 2.0, 0.0]).unwrap_err();
    assert!(e.to_string().contains("actions[1] = 2") && e.to_string().contains("Discrete(2)"), "{e}");
    let e = b.step(&[0.0, 0.5, 0.0]).unwrap_err();
    assert!(e.to_string().contains("actions[1] = 0.5"), "{e}");
    let e = b.step(&[0.0, 1.0]).unwrap_err();
    assert!(e.to_string().contains("actions"), "{e}");
    let e = b.step(&[0.0; 9]).unwrap_err();
    assert!(e.to_string().contains("length 9, expected 3"), "{e}");
    let e = b.reset(Some(&[1, 2]), None, ResetFaults::Sample, None).unwrap_err();
    assert!(e.to_string().contains("seeds"), "{e}");
    let cfg = EnvConfig { role: Role::Controller, ..Default::default() };
    let mut b = BatchEnv::new(cfg, 2, 1, 0, Autoreset::NextStep).unwrap();
    let e = b.step(&[0.0, 0.0, 0.0, 0.0, f64::NAN, 0.0]).unwrap_err();
    assert!(e.to_string().contains("actions[1, 1]"), "{e}");
    // Nothing moved: validation comes before any sub-env steps.
    assert_eq!(b.env(0).unwrap().episode_steps(), 0);
}

#[test]
fn a_worker_panic_poisons_until_reset() {
    let cfg = EnvConfig::default();
    for threads in [1, 2] {
        let mut b = BatchEnv::new(cfg, 64, threads, 0, Autoreset::NextStep).unwrap();
        b.reset(None, None, ResetFaults::Sample, None).unwrap();
        b.debug_panic_next_step(63);
        let e = b.step(&[0.0; 64]).unwrap_err();
        assert!(e.to_string().contains("must be reset"), "{e}");
        assert!(b.step(&[0.0; 64]).is_err());
        b.reset(None, None, ResetFaults::Sample, None).unwrap();
        b.step(&[0.0; 64]).unwrap();
    }
}

/// The analytic FTC's supervisor rule from the observation, as `scara_fault.policies`
/// states it: engaged, or (adaptive) a peak ratio (velocity, torque, kinematic) over 1,
/// or (`fixed`) a peak residual over the fixed threshold.
fn analytic_rule(role: Role, obs: &[f64], fixed: Option<f64>) -> bool {
    calibrated_rule(role, obs, fixed, [[1.0; 3]; 3])
}

/// The analytic rule with each family's (rows: velocity, torque, kinematic) and joint's
/// threshold on the peak ratios scaled (`[[1.0; 3]; 3]`: the adaptive rule).
fn calibrated_rule(role: Role, obs: &[f64], fixed: Option<f64>, scales: [[f64; 3]; 3]) -> bool {
    let mut at = 0;
    let mut engage = false;
    for f in role.obs_fields() {
        let v = &obs[at..at + f.width()];
        let family = ["peak_ratio", "peak_torque_ratio", "peak_kinematic_ratio"].iter().position(|n| *n == f.name());
        match f.name() {
            "engaged" => engage |= v[0] > 0.5,
            _ if fixed.is_none() && family.is_some() => {
                let s = scales[family.unwrap_or(0)];
                engage |= v.iter().zip(s).any(|(&x, c)| x > c)
            }
            "peak_residual" => engage |= fixed.is_some_and(|thr| v.iter().any(|&x| x > thr)),
            _ => {}
        }
        at += f.width();
    }
    engage
}

#[test]
fn a_native_rollout_is_the_step_loop_with_the_same_policy() {
    use scara_fault::{EpisodeSums, NativePolicy, RolloutOut, Trace};
    let cfg = EnvConfig::default();
    // 13 sub-envs (a group of four short at the end), episodes of 120 steps or a
    // 90-step call; post_after splits each episode.
    let (n, max_steps) = (13, 120u64);
    let d = cfg.role.obs_dim();
    let seeds: Vec<u64> = (0..n as u64).map(|i| 40 + i).collect();
    let post: Vec<f64> = (0..n).map(|i| 0.05 * i as f64).collect();
    let fixed = NativePolicy::AnalyticFixed { threshold: [0.1; 3] };
    let scales = [[0.5, 0.6, 0.7], [0.45, 0.55, 0.65], [0.8, 0.7, 0.75]];
    let calibrated = NativePolicy::AnalyticCalibrated { scales };
    for (policy, call_steps) in
        [(NativePolicy::AnalyticAdaptive, 120), (fixed, 120), (calibrated, 120), (NativePolicy::Never, 90)]
    {
        // The step loop.
        let mut b = BatchEnv::new(cfg, n, 1, max_steps, Autoreset::Disabled).unwrap();
        b.set_truth_every_step(true);
        b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
        let mut want = vec![EpisodeSums::default(); n];
        let mut alive = vec![true; n];
        let mut truth = b.outputs().truth.clone();
        let mut want_trace = vec![Vec::new(); n];
        let tdim = truth.len() / n;
        for _ in 0..call_steps {
            let obs = b.outputs().obs.clone();
            let acts: Vec<f64> = (0..n)
                .map(|i| {
                    let row = &obs[i * d..(i + 1) * d];
                    let engage = match policy {
                        NativePolicy::AnalyticAdaptive => analytic_rule(cfg.role, row, None),
                        NativePolicy::AnalyticFixed { threshold } => analytic_rule(cfg.role, row, Some(threshold[0])),
                        NativePolicy::AnalyticCalibrated { scales } => calibrated_rule(cfg.role, row, None, scales),
                        NativePolicy::Never => false,
                    };
                    if alive[i] {
                        want_trace[i].push(b.env(i).unwrap().sim().time());
                    }
                    f64::from(u8::from(engage))
                })
                .collect();
            b.step(&acts).unwrap();
            let out = b.outputs();
            for i in 0..n {
                if !alive[i] {
                    continue;
                }
                let env = b.env(i).unwrap();
                let s = &mut want[i];
                s.steps += 1;
                s.episode_return += out.reward[i];
                if env.sim().time() > post[i] {
                    for j in 0..3 {
                        s.track_sq[j] += env.last_report().track_sq[j];
                    }
                    s.post_steps += 1;
                }
                truth[i * tdim..(i + 1) * tdim].copy_from_slice(&out.truth[i * tdim..(i + 1) * tdim]);
                alive[i] = !(out.terminated[i] || out.truncated[i]);
            }
        }
        for threads in [1, 2] {
            for lanes in [true, false] {
                let mut r = BatchEnv::new(cfg, n, threads, max_steps, Autoreset::Disabled).unwrap();
                r.set_lanes(lanes);
                r.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
                let mut sums = vec![EpisodeSums::default(); n];
                let mut end_truth = vec![0.0; truth.len()];
                let (mut time, mut peak) = (vec![f64::NAN; n * call_steps], vec![f64::NAN; n * call_steps]);
                let trace = Some(Trace { time: &mut time, peak: &mut peak });
                let out = RolloutOut { sums: &mut sums, truth: &mut end_truth, trace };
                r.rollout(&[policy], call_steps as u64, &post, out).unwrap();
                let what = format!("{policy:?} threads={threads} lanes={lanes}");
                for i in 0..n {
                    assert_eq!(sums[i], want[i], "{what}: sub-env {i}'s sums");
                    let k = want_trace[i].len();
                    assert_eq!(sums[i].steps as usize, k);
                    assert_eq!(&time[i * call_steps..i * call_steps + k], &want_trace[i][..], "{what}: trace {i}");
                    assert!(peak[i * call_steps..i * call_steps + k].iter().all(|p| p.is_finite() && *p >= 0.0));
                }
                assert!(r.outputs().truth == truth, "{what}: the ground truth at the episodes' ends");
                assert!(end_truth == truth, "{what}: the ground truth returned");
            }
        }
        if policy != NativePolicy::Never {
            let engaged = (0..n).filter(|&i| b.env(i).unwrap().sim().engaged().0).count();
            assert!(engaged > 0 && engaged < n, "the episodes exercise both branches: {engaged} of {n} engaged");
        }
    }
}

#[test]
fn a_rollout_refuses_what_it_cannot_run() {
    use scara_fault::{EpisodeSums, NativePolicy, RolloutOut, MAX_POLICIES};
    let mut sums = vec![EpisodeSums::default(); 4];
    let mut truth = vec![0.0; 4 * scara_fault::info::TRUTH_DIM];
    let mut run = |b: &mut BatchEnv, p: &[NativePolicy], post: &[f64]| {
        b.rollout(p, 10, post, RolloutOut { sums: &mut sums, truth: &mut truth, trace: None })
    };
    let mut b = BatchEnv::new(EnvConfig::default(), 4, 1, 10, Autoreset::NextStep).unwrap();
    let err = run(&mut b, &[NativePolicy::Never], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("disabled"), "{err}");
    let cfg = EnvConfig { role: Role::Controller, ..Default::default() };
    let mut b = BatchEnv::new(cfg, 4, 1, 10, Autoreset::Disabled).unwrap();
    let err = run(&mut b, &[NativePolicy::AnalyticAdaptive], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("supervisor"), "{err}");
    assert!(run(&mut b, &[NativePolicy::Never], &[0.0; 4]).is_ok());
    let err = run(&mut b, &[NativePolicy::Never], &[0.0; 3]).unwrap_err();
    assert!(err.to_string().contains("post_after"), "{err}");
    let err = run(&mut b, &[NativePolicy::Never; 2], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("sums"), "{err}: two policies need twice the sums");
    let err = run(&mut b, &[], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("policies"), "{err}");
    let err = run(&mut b, &[NativePolicy::Never; MAX_POLICIES + 1], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("policies"), "{err}");
    let mut b = BatchEnv::new(EnvConfig::default(), 4, 1, 10, Autoreset::Disabled).unwrap();
    let bad = NativePolicy::AnalyticFixed { threshold: [0.02, 0.0, 0.02] };
    let err = run(&mut b, &[bad], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("fixed_threshold[1]"), "{err}");
    let bad = NativePolicy::AnalyticCalibrated { scales: [[1.0; 3], [1.0, f64::NAN, 1.0], [1.0; 3]] };
    let err = run(&mut b, &[bad], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("scales[4]"), "{err}");
    let err = NativePolicy::from_name("analytic_calibrated", Some(&[1.0; 3])).unwrap_err();
    assert!(err.to_string().contains("length 3, expected 9"), "{err}");
}

#[test]
fn policies_rolled_out_together_get_the_bits_of_their_own_rollouts() {
    use scara_fault::{EpisodeSums, NativePolicy, RolloutOut, Trace};
    // Episodes long enough that the faults start and the analytic FTC engages on some
    // (a fork), while NoFTC and the same policy twice never part.
    let fixed = NativePolicy::AnalyticFixed { threshold: [0.1; 3] };
    let policies = [NativePolicy::AnalyticAdaptive, NativePolicy::Never, fixed, NativePolicy::AnalyticAdaptive];
    let (n, steps) = (11, 150usize);
    let td = scara_fault::info::TRUTH_DIM;
    let seeds: Vec<u64> = (0..n as u64).map(|i| 900 + i).collect();
    let post = vec![0.4; n];
    for role in [Role::Supervisor, Role::Isolator] {
        let cfg = EnvConfig { role, ..Default::default() };
        let run = |ps: &[NativePolicy], threads: usize| {
            let k = ps.len();
            let mut b = BatchEnv::new(cfg, n, threads, 120, Autoreset::Disabled).unwrap();
            b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
            let mut sums = vec![EpisodeSums::default(); k * n];
            let mut truth = vec![0.0; k * n * td];
            let (mut time, mut peak) = (vec![f64::NAN; k * n * steps], vec![f64::NAN; k * n * steps]);
            let trace = Some(Trace { time: &mut time, peak: &mut peak });
            b.rollout(ps, steps as u64, &post, RolloutOut { sums: &mut sums, truth: &mut truth, trace }).unwrap();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (sums, bits(&truth), bits(&time), bits(&peak), b.outputs().obs.clone())
        };
        for threads in [1, 2] {
            let (sums, truth, time, peak, obs) = run(&policies, threads);
            let mut engaged = 0;
            for (p, &policy) in policies.iter().enumerate() {
                let (s1, t1, tm1, pk1, obs1) = run(&[policy], 1);
                let what = format!("{role:?} threads={threads} policy {p} ({policy:?})");
                assert_eq!(&sums[p * n..(p + 1) * n], &s1[..], "{what}: sums");
                assert!(truth[p * n * td..(p + 1) * n * td] == t1[..], "{what}: truth");
                assert!(time[p * n * steps..(p + 1) * n * steps] == tm1[..], "{what}: trace time");
                assert!(peak[p * n * steps..(p + 1) * n * steps] == pk1[..], "{what}: trace peak");
                if p == 0 {
                    assert!(obs == obs1, "{what}: the batch ends as policy 0's episodes");
                    let at = td * n; // engaged flags differ between policy 0 and NoFTC somewhere
                    engaged = (0..n)
                        .filter(|&i| truth[i * td..(i + 1) * td] != truth[at + i * td..at + (i + 1) * td])
                        .count();
                }
            }
            assert!(engaged > 0 && engaged < n, "{role:?}: {engaged} of {n} episodes fork");
        }
    }
}

/// Sub-envs that diverge in the middle of a control period (a low `max_speed`) leave
/// the rest of their group to the scalar step for the rest of the period: the bank
/// filters the group held in lanes go back to the banks first. Every sub-env's whole
/// state (bank included) is the same with the lanes on and off, and its trace that of
/// its single env.
#[test]
fn a_sub_env_diverging_mid_period_leaves_its_group_the_bits_of_the_scalar_step() {
    let mut cfg = EnvConfig::default();
    cfg.sim.max_speed = 1.2;
    let (n, steps) = (24, 60);
    let mut states = Vec::new();
    let mut ends = 0;
    for lanes in [true, false] {
        let mut b = BatchEnv::new(cfg, n, 1, 10_000, Autoreset::NextStep).unwrap();
        b.set_lanes(lanes);
        let seeds: Vec<u64> = (0..n as u64).map(|i| 300 + i).collect();
        b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
        let mut mid = Vec::new();
        for _ in 0..steps {
            b.step(&vec![0.0; n]).unwrap();
            // The period's step count tells where in the period the divergence came.
            for i in 0..n {
                if b.outputs().terminated[i] {
                    mid.push(b.env(i).unwrap().sim().steps() % cfg.sim.frame_skip as u64);
                }
            }
        }
        ends = mid.len();
        assert!(mid.iter().any(|&k| k != 0), "no sub-env diverged inside a period (lanes={lanes}): {mid:?}");
        states.push((0..n).map(|i| b.env(i).unwrap().to_bytes().unwrap()).collect::<Vec<_>>());
    }
    assert!(ends >= 3, "only {ends} divergences");
    for (i, (on, off)) in states[0].iter().zip(&states[1]).enumerate() {
        assert!(on == off, "sub-env {i}: state differs with lanes on and off");
    }
    let on = run_batch(cfg, n, 1, 300, steps, 10_000, Autoreset::NextStep, true);
    for i in [0, 7, 13, 23] {
        assert!(on[i] == run_single(cfg, 300, i, steps, 10_000, Autoreset::NextStep), "sub-env {i}");
    }
}

/// A configuration with every numeric key of the simulation, the threshold, the
/// observer and the sampler moved off its default (by a factor in [0.5, 2], or to
/// another setting), so that a lane step that forgets a factor (a safety of 1, a gain,
/// a per-joint value) differs from the scalar step somewhere.
fn non_default(role: Role, rng: &mut Mix) -> EnvConfig {
    let mut cfg = EnvConfig { role, ..Default::default() };
    let s = &mut cfg.sim;
    s.frame_skip = [5, 10, 20][(rng.next() % 3) as usize];
    s.dt = [0.001, 0.0005, 0.002][(rng.next() % 3) as usize];
    for j in 0..3 {
        s.control.kp[j] *= rng.f(0.5, 2.0);
        s.control.kd[j] *= rng.f(0.5, 2.0);
        s.control.tau_max[j] *= rng.f(0.5, 2.0);
        s.threshold.fixed[j] *= rng.f(0.5, 2.0);
    }
    // One observer gain for joints 1 and 2 (the torque residual's identity needs
    // Gamma to commute with M), another for joint 3.
    let g = s.observer.gamma[0] * rng.f(0.5, 2.0);
    s.observer.gamma = Vector3::new(g, g, s.observer.gamma[2] * rng.f(0.5, 2.0));
    let o = &mut s.observer;
    for x in [&mut o.gain_h, &mut o.gain_l, &mut o.gain_s] {
        *x *= rng.f(0.5, 2.0);
    }
    o.dead_zone = rng.f(0.0, 0.01);
    let t = &mut s.threshold;
    t.safety = [0.6, 0.85, 1.3, 1.7][(rng.next() % 4) as usize];
    for x in [
        &mut t.rho,
        &mut t.noise_sigmas,
        &mut t.floor,
        &mut t.kinematic_gain,
        &mut t.kinematic_floor,
        &mut t.torque_filter,
        &mut t.torque_floor,
    ] {
        *x *= rng.f(0.5, 2.0);
    }
    let p = &mut cfg.sampler;
    p.healthy_prob = 0.25;
    p.max_faults = 3;
    p.extra_fault_prob = 0.5;
    p.onset = (0.1, 0.6);
    p.magnitude_scale = (0.3, 1.5);
    p.mass_mismatch = rng.f(0.0, 0.1);
    p.length_mismatch = rng.f(0.0, 0.05);
    for x in
        [&mut p.viscous, &mut p.coulomb, &mut p.disturbance, &mut p.noise_q, &mut p.noise_qd, &mut p.initial_offset]
    {
        *x *= rng.f(0.5, 2.0);
    }
    for j in 0..3 {
        cfg.reward.tracking_tol[j] *= rng.f(0.5, 2.0);
        cfg.action_scale[j] *= rng.f(0.5, 2.0);
    }
    p.plant_excess = rng.f(1.0, 1.5);
    p.quantization = [0.0, 1e-4, 5e-4][(rng.next() % 3) as usize];
    // Gains that keep q3's gravity sag inside the references' stop margin (others are refused).
    let margin = scara_fault::STOP_MARGIN * cfg.sampler.nominal.l3;
    let sag = cfg.stop_sag();
    if sag > margin {
        cfg.sim.control.kp[2] *= 1.01 * sag / margin;
    }
    cfg.validate().unwrap();
    cfg
}

#[test]
fn lanes_match_the_single_env_under_non_default_configurations() {
    // The defaults hide a forgotten factor (a safety of 1.0): dropping `* safety` from
    // the lane detection passed every other test. Twelve configurations per role with
    // every key moved; 8 sub-envs (two lane groups) against their single envs.
    let mut rng = Mix(2027);
    for role in [Role::Supervisor, Role::Isolator, Role::Controller] {
        for k in 0..12 {
            let cfg = non_default(role, &mut rng);
            let (n, steps, max_steps) = (8, 120, 60);
            let batch = run_batch(cfg, n, 1, 300 + k, steps, max_steps, Autoreset::NextStep, true);
            for (i, b) in batch.iter().enumerate() {
                let single = run_single(cfg, 300 + k, i, steps, max_steps, Autoreset::NextStep);
                assert!(*b == single, "{role:?} configuration {k}: sub-env {i} differs from its single env");
            }
        }
    }
}

/// A batch saved mid-run ([`BatchEnv::to_bytes`]) and restored on another thread count
/// steps on with the bits of the original, across pending autoresets; a damaged state
/// is refused.
#[test]
fn a_saved_batch_continues_bit_for_bit() {
    for mode in [Autoreset::NextStep, Autoreset::SameStep] {
        let cfg = EnvConfig::default();
        let (n, d) = (6, cfg.role.obs_dim());
        let mut a = BatchEnv::new(cfg, n, 1, 30, mode).unwrap();
        let seeds: Vec<u64> = (0..n as u64).map(|i| 900 + i).collect();
        a.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
        let mut acts = vec![0.0; n];
        let fill = |t: usize, acts: &mut Vec<f64>| {
            for (i, x) in acts.iter_mut().enumerate() {
                *x = if (i + t) % 29 == 0 { 1.0 } else { 0.0 };
            }
        };
        for t in 0..45 {
            fill(t, &mut acts);
            a.step(&acts).unwrap();
        }
        let bytes = a.to_bytes().unwrap();
        let mut b = BatchEnv::from_bytes(&bytes, 2).unwrap();
        assert_eq!(b.outputs().obs[..n * d], a.outputs().obs[..n * d]);
        for t in 45..120 {
            fill(t, &mut acts);
            a.step(&acts).unwrap();
            b.step(&acts).unwrap();
            let (x, y) = (a.outputs(), b.outputs());
            assert!(x.obs.iter().zip(y.obs.iter()).all(|(p, q)| p.to_bits() == q.to_bits()), "{mode:?} step {t}");
            assert_eq!(
                x.reward.iter().map(|r| r.to_bits()).collect::<Vec<_>>(),
                y.reward.iter().map(|r| r.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(x.terminated[..n], y.terminated[..n]);
            assert_eq!(x.truncated[..n], y.truncated[..n]);
        }
        let mut bad = bytes.clone();
        bad[bytes.len() / 3] ^= 1;
        assert!(BatchEnv::from_bytes(&bad, 1).is_err());
    }
}
