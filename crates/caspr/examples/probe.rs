use burn::tensor::activation::{sigmoid, softplus};
use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
fn main() {
    let device = Device::flex();
    let n = 2048 * 64;
    let x: Tensor<3> =
        tensor((0..n).map(|i| (i % 97) as f32 / 50.0 - 1.0).collect(), [1, 2048, 64], &device);
    let w: Tensor<2> = tensor(vec![0.01; 64 * 64], [64, 64], &device);
    let time = |name: &str, f: &dyn Fn() -> Tensor<3>| {
        let _ = to_vec(f());
        let t = std::time::Instant::now();
        for _ in 0..50 {
            let y = f();
            std::hint::black_box(&y);
            let _ = y.into_data();
        }
        println!("{name:<20} {:8.3} ms", t.elapsed().as_secs_f64() * 1e3 / 50.0);
    };
    time("softplus", &|| softplus(x.clone(), 1.0));
    time("sigmoid", &|| sigmoid(x.clone()));
    time("exp", &|| x.clone().exp());
    time("log1p", &|| x.clone().log1p());
    time("mul", &|| x.clone() * x.clone());
    time("add scalar", &|| x.clone() + 1.0);
    time("matmul 2048x64x64", &|| x.clone().matmul(w.clone().reshape([1, 64, 64])));
    time("mask_where", &|| {
        let m = x.clone().greater_elem(0.0);
        x.clone().mask_where(m, x.clone() * 2.0)
    });
}
