//! The one schema, four views: CSV written and read back, the FITS table, the log line.

use ag_imaging::{read_tables, write_fits, Column, Image, Storage};
use ag_telemetry::{fits_table, log_line, read_csv, CsvWriter, FrameStatus, Mode, Phase, TelemetryRow};

fn row(frame: u32) -> TelemetryRow {
    let mut r = TelemetryRow::blank(7, Mode::Mos, Phase::Guiding);
    r.exposure = 2;
    r.frame = frame;
    r.time_utc = "2026-09-20T04:08:32.267Z".into();
    r.dx_arcsec = 0.125;
    r.dy_arcsec = -1.5;
    r.applied_dx_arcsec = -0.0375;
    r.n_stars = 6;
    r.fwhm_arcsec = 0.8;
    r.status = FrameStatus::Guiding;
    r.true_dx_arcsec = 0.1;
    r
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ag-telemetry-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join("telemetry.csv")
}

#[test]
fn csv_round_trips_every_column_and_none_stays_none() {
    let path = tmp("rt");
    let mut w = CsvWriter::new(std::fs::File::create(&path).unwrap()).unwrap();
    let rows = [row(1), row(2)];
    for r in &rows {
        w.write(r).unwrap();
    }
    drop(w);
    let text = std::fs::read_to_string(&path).unwrap();
    assert_eq!(text.lines().next().unwrap(), TelemetryRow::columns().join(","));
    let back = read_csv(&path).unwrap();
    assert!(back.warnings.is_empty());
    assert_eq!(back.rows.len(), 2);
    for ((line, got), want) in back.rows.iter().zip(&rows) {
        assert!(*line >= 2);
        assert_eq!(got.mode, Mode::Mos);
        assert_eq!(got.phase, Phase::Guiding);
        assert_eq!(got.status, FrameStatus::Guiding);
        assert_eq!(got.dy_arcsec, want.dy_arcsec);
        assert_eq!(got.true_dx_arcsec, want.true_dx_arcsec);
        assert!(got.drot_mdeg.is_nan() && got.true_dy_arcsec.is_nan(), "none is written empty and read as none");
    }
}

#[test]
fn a_cut_last_line_is_left_out_with_a_warning_and_a_bad_field_is_named() {
    let path = tmp("cut");
    let mut w = CsvWriter::new(std::fs::File::create(&path).unwrap()).unwrap();
    w.write(&row(1)).unwrap();
    w.write(&row(2)).unwrap();
    drop(w);
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.truncate(text.len() - 40);
    std::fs::write(&path, &text).unwrap();
    let back = read_csv(&path).unwrap();
    assert_eq!(back.rows.len(), 1);
    assert_eq!(back.warnings.len(), 1, "{:?}", back.warnings);
    assert!(back.warnings[0].contains("line 3"), "{}", back.warnings[0]);

    let text = std::fs::read_to_string(&path).unwrap().replacen("0.125000", "zero", 1) + "\n";
    std::fs::write(&path, text).unwrap();
    let e = read_csv(&path).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("dx_arcsec") && e.contains("zero"), "{e}");
}

#[test]
fn the_fits_table_has_every_csv_column_truth_included() {
    let table = fits_table(&[row(1), row(2), row(3)]);
    let names: Vec<String> = table.columns.iter().map(|(n, _)| n.clone()).collect();
    let want: Vec<String> = TelemetryRow::columns().iter().map(|c| c.to_ascii_uppercase()).collect();
    assert_eq!(names, want);
    assert!(names.iter().any(|n| n == "TRUE_DX_ARCSEC"));
    let image = Image { nx: 2, ny: 2, data: vec![0.0; 4], header: Default::default() };
    let bytes = write_fits(&image, Storage::Float32, &[table]);
    let back = read_tables(&bytes).unwrap();
    let t = back.iter().find(|t| t.name == "AGTELEM").unwrap();
    assert_eq!(t.n_rows(), 3);
    match t.column("TRUE_DX_ARCSEC").unwrap() {
        Column::F64(v) => assert_eq!(v, &vec![0.1; 3]),
        other => panic!("TRUE_DX_ARCSEC is {other:?}"),
    }
    match t.column("STATUS").unwrap() {
        Column::Str(v, _) => assert_eq!(v[0].trim(), "guiding"),
        other => panic!("STATUS is {other:?}"),
    }
}

#[test]
fn the_log_line_names_each_value_and_marks_none() {
    let l = log_line(&row(4));
    assert!(l.starts_with("weave-ag-frame v1 "), "{l}");
    for part in ["ob=7", "exp=2", "frame=4", "mode=MOS", "phase=guiding", "status=guiding", "dx=", "drot=-"] {
        assert!(l.contains(part), "{part} missing from {l}");
    }
}
