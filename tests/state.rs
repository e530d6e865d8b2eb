//! Saved states are untrusted input: a damaged or hand-made state either fails to
//! restore with a typed error or restores to an env that steps without panicking and
//! keeps its observations finite. Deterministic byte mutations (no Python needed).

use nalgebra::Vector3;
mod common;

use common::Mix;
use scara_fault::codec::{seal, unseal};
use scara_fault::role::MAX_OBS;
use scara_fault::{Action, Env, EnvConfig, Error, Role};

fn actions(role: Role) -> Action {
    match role {
        Role::Supervisor => Action::Engage(true),
        Role::Isolator => Action::Isolate([true, false, true]),
        Role::Controller => Action::Correction(Vector3::new(0.3, -0.2, 0.1)),
    }
}

#[test]
fn damaged_states_are_refused_or_step_finitely() {
    let mut rng = Mix(7);
    let (mut refused, mut restored) = (0, 0);
    for role in [Role::Supervisor, Role::Isolator, Role::Controller] {
        let mut env = Env::new(EnvConfig { role, ..Default::default() }).unwrap();
        env.reset(Some(11), None, Some(false)).unwrap();
        for _ in 0..120 {
            env.step(actions(role)).unwrap();
        }
        // The payload under the checksum (a damaged sealed state never gets this far:
        // `every_damaged_sealed_state_is_refused`); damaged and sealed again, it tests
        // the checks that decoding and restoring make.
        let blob = unseal(&env.to_bytes().unwrap()).unwrap().to_vec();
        for _ in 0..1500 {
            let mut b = blob.clone();
            for _ in 0..1 + rng.next() % 3 {
                let at = (rng.next() % b.len() as u64) as usize;
                b[at] = rng.next() as u8;
            }
            if rng.next() % 8 == 0 {
                b.truncate((rng.next() % b.len() as u64) as usize);
            }
            match Env::from_bytes(&seal(&b)) {
                Err(e) => {
                    // A typed error about the value, never a (caught) panic.
                    assert!(!matches!(e, Error::Panicked(_)), "{e}");
                    refused += 1;
                }
                Ok(mut e) => {
                    restored += 1;
                    let role = e.config().role;
                    let mut obs = [0.0; MAX_OBS];
                    for _ in 0..30 {
                        let out = e.step(actions(role)).unwrap();
                        e.write_obs(&mut obs[..role.obs_dim()]);
                        assert!(obs[..role.obs_dim()].iter().all(|x| x.is_finite()));
                        assert!(out.reward.total().is_finite());
                        if out.termination.is_some() {
                            e.reset(Some(1), None, None).unwrap();
                        }
                    }
                }
            }
        }
    }
    // Both branches are exercised (the test is not vacuous).
    assert!(refused > 100 && restored > 100, "refused {refused}, restored {restored}");
}

#[test]
fn an_intact_state_round_trips_bit_for_bit() {
    let mut env = Env::new(EnvConfig { role: Role::Isolator, ..Default::default() }).unwrap();
    env.reset(Some(3), None, Some(false)).unwrap();
    for _ in 0..80 {
        env.step(actions(Role::Isolator)).unwrap();
    }
    let mut twin = Env::from_bytes(&env.to_bytes().unwrap()).unwrap();
    let (mut a, mut b) = ([0.0; MAX_OBS], [0.0; MAX_OBS]);
    for _ in 0..50 {
        env.step(actions(Role::Isolator)).unwrap();
        twin.step(actions(Role::Isolator)).unwrap();
        env.write_obs(&mut a);
        twin.write_obs(&mut b);
        assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits));
    }
}

#[test]
fn every_state_the_kernel_reaches_restores() {
    // The checks on restore refuse only what the kernel never holds: states saved at
    // every point of many randomised episodes (faults, accommodation, all roles) restore.
    let mut rng = Mix(99);
    for role in [Role::Supervisor, Role::Isolator, Role::Controller] {
        let mut env = Env::new(EnvConfig { role, ..Default::default() }).unwrap();
        for episode in 0..40 {
            env.reset(Some(episode), None, None).unwrap();
            for k in 0..300 {
                let a = match role {
                    Role::Supervisor => Action::Engage(k > 150),
                    Role::Isolator => Action::Isolate([k > 100, rng.next() % 2 == 0, false]),
                    Role::Controller => {
                        let u = |r: &mut Mix| (r.next() % 2001) as f64 / 1000.0 - 1.0;
                        Action::Correction(Vector3::new(u(&mut rng), u(&mut rng), u(&mut rng)))
                    }
                };
                let out = env.step(a).unwrap();
                if k % 37 == 0 || out.termination.is_some() {
                    if let Err(e) = Env::from_bytes(&env.to_bytes().unwrap()) {
                        panic!("{role:?} episode {episode} step {k}: {e}");
                    }
                }
                if out.termination.is_some() {
                    break;
                }
            }
        }
    }
}

#[test]
fn every_damaged_sealed_state_is_refused() {
    let mut env = Env::new(EnvConfig::default()).unwrap();
    env.reset(Some(5), None, Some(false)).unwrap();
    for _ in 0..60 {
        env.step(Action::Engage(false)).unwrap();
    }
    let blob = env.to_bytes().unwrap();
    let mut rng = Mix(3);
    for _ in 0..2000 {
        let mut b = blob.clone();
        let at = (rng.next() % b.len() as u64) as usize;
        b[at] ^= 1 << (rng.next() % 8);
        assert!(matches!(Env::from_bytes(&b), Err(Error::State(_))), "flip at byte {at}");
    }
    assert!(Env::from_bytes(&blob[..blob.len() - 1]).is_err());
    assert!(Env::from_bytes(&blob).is_ok());
}

/// The generator's state is odd; an even one (0 made the normal sampler spin forever)
/// is refused even under a valid checksum. The payload ends with the RNG's state and
/// the step counter, two postcard varints (a byte with its top bit set continues one).
#[test]
fn an_even_rng_state_is_refused() {
    let mut env = Env::new(EnvConfig::default()).unwrap();
    env.reset(Some(9), None, Some(false)).unwrap();
    env.step(Action::Engage(false)).unwrap();
    let payload = unseal(&env.to_bytes().unwrap()).unwrap().to_vec();
    let varint_start = |end: usize| {
        let mut s = end - 1;
        while s > 0 && payload[s - 1] & 0x80 != 0 {
            s -= 1;
        }
        s
    };
    let steps = varint_start(payload.len());
    let rng = varint_start(steps);
    for even in [vec![0u8], vec![2], vec![0x80, 0x80, 0x04]] {
        let b = [&payload[..rng], &even[..], &payload[steps..]].concat();
        match Env::from_bytes(&seal(&b)) {
            Err(Error::State(msg)) => assert!(msg.contains("RNG state"), "{msg}"),
            other => panic!("an even RNG state {even:?} was not refused: {:?}", other.map(|_| ())),
        }
    }
    // The splice itself is sound: the odd state it replaced restores.
    let same = [&payload[..rng], &payload[rng..steps], &payload[steps..]].concat();
    assert!(Env::from_bytes(&seal(&same)).is_ok());
}
