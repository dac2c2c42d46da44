//! A batch spread over two real local servers gives exactly one server's trajectories.

mod common;

use common::{client, random_offered, server, TIMEOUT};
use junction_client::spread::{blocks, Spread};
use junction_client::{Autoreset, ErrorCode, MakeOptions, ResetOptions, Value};
use rand::SeedableRng;

const N: u32 = 5;

#[test]
fn blocks_are_contiguous_and_even() {
    assert_eq!(blocks(5, 2), vec![(0, 3), (3, 2)]);
    assert_eq!(blocks(6, 3), vec![(0, 2), (2, 2), (4, 2)]);
}

#[test]
fn two_servers_step_like_one() {
    let (a, b) = (server(), server());
    for mode in [Autoreset::NextStep, Autoreset::SameStep] {
        let opts = MakeOptions::builtin("t-junction-left")
            .num_envs(N)
            .seed(100)
            .autoreset(mode)
            .set("traffic.density", Value::Float(0.2));
        let mut one = client(&a);
        let envs = one.make(&opts).unwrap();
        let mut spread = Spread::make(&[a.endpoint(), b.endpoint()], TIMEOUT, &opts).unwrap();
        assert_eq!(spread.spec(), &envs.spec);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        // Each env's own seed sequence (no seed given), then explicit seeds.
        for reset in [ResetOptions::default(), ResetOptions::seed(9)] {
            let mut x = one.reset(&envs, &reset).unwrap();
            let mut y = spread.reset(&reset).unwrap();
            let mut ended = 0;
            for step in 0..80 {
                assert_eq!(x.observations(), y.observations(), "{mode:?} step {step}");
                assert_eq!(x.masks(), y.masks());
                assert_eq!(x.rewards(), y.rewards());
                assert_eq!(x.terminated(), y.terminated());
                assert_eq!(x.truncated(), y.truncated());
                for e in 0..N as usize {
                    let (i, j) = (x.info(e), y.info(e));
                    assert_eq!(
                        i.map(|i| (&i.agents, i.reset, i.seed)),
                        j.map(|j| (&j.agents, j.reset, j.seed))
                    );
                }
                ended += x.terminated().iter().filter(|&&t| t).count();
                let actions = random_offered(&x, &mut rng);
                x = one.step(&envs, &actions).unwrap();
                y = spread.step(&actions).unwrap();
            }
            assert!(ended >= N as usize, "{mode:?}: episodes must end and restart ({ended})");
        }
        // Only some envs, across the block boundary, with their own seeds.
        let some = ResetOptions::seeds(vec![4, 5]).only(vec![1, 3]);
        let (x, y) = (one.reset(&envs, &some).unwrap(), spread.reset(&some).unwrap());
        assert_eq!(x.observations(), y.observations());
        assert_eq!(one.render(&envs, 3, Some((80, 60))).unwrap(), spread.render(3, Some((80, 60))).unwrap());
        // A wrong action count is refused as one server refuses it, before anything moves.
        let e1 = one.step(&envs, &[0; 4]).unwrap_err();
        let e2 = spread.step(&[0; 4]).unwrap_err();
        assert_eq!((e1.code(), e2.code()), (Some(ErrorCode::BadAction), Some(ErrorCode::BadAction)));
        let (x, y) = (one.step(&envs, &[0; N as usize]).unwrap(), spread.step(&[0; N as usize]).unwrap());
        assert_eq!(x.observations(), y.observations());
        one.close(envs).unwrap();
        spread.close().unwrap();
    }
}
