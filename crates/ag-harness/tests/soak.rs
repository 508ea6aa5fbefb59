//! A short soak (issue 18): six OBs in one process, LIFU and MOS in turn, each with three random
//! faults. Every OB ends with a result (done, or failed with a reason), no correction passes the
//! gate, and file descriptors stay flat. The night-long soak is `examples/soak.rs`.

#[test]
fn a_short_night_with_random_faults_keeps_every_ob_and_every_correction_within_the_gate() {
    let gate = ag_guide::engine::CorrectionGate::default();
    let obs = ag_harness::soak::soak(6, 900.0, 3, 40, &mut |_| {}).unwrap();
    assert_eq!(obs.len(), 6);
    for o in &obs {
        assert!(o.max_correction_arcsec <= gate.max_step_arcsec, "{o:?}");
        // Accounted for: guided, or its acquisition failed and said why.
        assert!(o.guide_frames > 0 || o.outcome.starts_with("acquisition failed: "), "{o:?}");
    }
    assert!(obs.iter().filter(|o| o.outcome == "done").count() >= 3, "{obs:#?}");
    assert!(obs.iter().any(|o| o.warnings > 0), "faults were met and said: {obs:#?}");
    let (first, last) = (obs[0].fds, obs[obs.len() - 1].fds);
    assert!(last <= first + 2, "file descriptors {first} -> {last}");
}
