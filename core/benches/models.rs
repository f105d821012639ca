//! Benchmarks of the core models (issue #2 targets on this 2-core machine: FK + Jacobian + DLS
//! under 5 µs, field + gradient under 2 µs, one tip solve under 50 µs).

use criterion::{criterion_group, criterion_main, Criterion};
use gateway_core::guidewire::{predict_tip, Guidewire, TipPose};
use gateway_core::kinematics::{ArmModel, DlsConfig, JacobianDecomposition, JointVector, Twist};
use gateway_core::magnet::{pose_from_axis, CylinderMagnet};
use nalgebra::{Point3, Vector3};
use std::hint::black_box;

fn kinematics(c: &mut Criterion) {
    let arm = ArmModel::default();
    let q = JointVector::from_column_slice(&[0.2, 0.7, -0.4, -1.4, 0.3, 1.0, -0.5]);
    let dx = Twist::new(0.001, -0.002, 0.0005, 0.001, 0.0, -0.002);
    let config = DlsConfig::default();
    c.bench_function("fk_jacobian_dls", |b| {
        b.iter(|| {
            let fk = arm.forward(black_box(&q));
            let dec = JacobianDecomposition::new(fk.magnet_jacobian());
            black_box(dec.dls(black_box(&dx), &config))
        })
    });
    c.bench_function("fk_only", |b| {
        b.iter(|| black_box(arm.forward(black_box(&q))))
    });
    // Baseline: a full SVD of the same Jacobian with nalgebra, the textbook route to J†.
    let j = arm.forward(&q).magnet_jacobian();
    c.bench_function("baseline_svd_6x7", |b| {
        b.iter(|| black_box(nalgebra::SVD::new(black_box(j), true, true)))
    });
}

fn magnet(c: &mut Criterion) {
    let m = CylinderMagnet::default();
    let p = Point3::new(0.03, 0.02, 0.13);
    c.bench_function("field_and_gradient", |b| {
        b.iter(|| black_box(m.field_and_gradient_local(black_box(&p))))
    });
    c.bench_function("field_only", |b| {
        b.iter(|| black_box(m.field_local(black_box(&p))))
    });
    // Baseline: the point-dipole approximation the exact model replaces.
    c.bench_function("baseline_dipole_field", |b| {
        b.iter(|| black_box(m.dipole_field_local(black_box(&p))))
    });
}

fn guidewire(c: &mut Criterion) {
    let wire = Guidewire::default();
    c.bench_function("tip_solve", |b| {
        b.iter(|| black_box(wire.solve(black_box(0.08), black_box(1.9))))
    });
    // The tip in the magnet's field (torque and body force, a 64-link chain by Newton), against
    // the closed form above in the same run: the magnet at d/R = 2.64, azimuth 90°.
    let m = CylinderMagnet::default();
    let pose = pose_from_axis(Point3::new(0.0, 0.132, 0.0), &Vector3::y()).unwrap();
    let tip = TipPose {
        base_m: Point3::origin(),
        direction: Vector3::x_axis(),
    };
    c.bench_function("predict_tip_with_force", |b| {
        b.iter(|| black_box(predict_tip(&m, black_box(&pose), &wire, &tip)))
    });
}

criterion_group!(benches, kinematics, magnet, guidewire);
criterion_main!(benches);
