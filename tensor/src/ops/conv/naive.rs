//! Direct-loop convolutions straight from the formulas of the module docs:
//! the oracles of the optimised kernels. Slow; for tests and audits only.

use super::kernels::Geometry;
use super::{
    conv_geometry, conv_transpose_geometry, shape_of, Conv2dParams, Conv3dParams, ConvParams,
};
use crate::element::Element;
use crate::error::Result;
use crate::Tensor;

/// Calls `f(b, o, i, out_flat, in_flat, w_flat)` for every term
/// `y[b, o, out] += w[o, i, κ] · x[b, i, in]` of the convolution sum.
fn for_each_term(g: &Geometry, mut f: impl FnMut(usize, usize, usize, usize, usize, usize)) {
    let [kd_n, kh_n, kw_n] = g.kernel;
    let [d_in, h_in, w_in] = g.input;
    let [d_out, h_out, w_out] = g.output;
    for b in 0..g.batch {
        for o in 0..g.c_out {
            for i in 0..g.c_in {
                for od in 0..d_out {
                    for oh in 0..h_out {
                        for ow in 0..w_out {
                            let out_flat = (od * h_out + oh) * w_out + ow;
                            for kd in 0..kd_n {
                                for kh in 0..kh_n {
                                    for kw in 0..kw_n {
                                        let id = (od * g.stride[0] + kd) as isize
                                            - g.padding[0] as isize;
                                        let ih = (oh * g.stride[1] + kh) as isize
                                            - g.padding[1] as isize;
                                        let iw = (ow * g.stride[2] + kw) as isize
                                            - g.padding[2] as isize;
                                        if id < 0
                                            || ih < 0
                                            || iw < 0
                                            || id >= d_in as isize
                                            || ih >= h_in as isize
                                            || iw >= w_in as isize
                                        {
                                            continue;
                                        }
                                        let in_flat = ((id as usize * h_in) + ih as usize) * w_in
                                            + iw as usize;
                                        let w_flat = (((o * g.c_in + i) * kd_n + kd) * kh_n + kh)
                                            * kw_n
                                            + kw;
                                        f(b, o, i, out_flat, in_flat, w_flat);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `(y, dx, dw)` buffers of a geometry: the conv sum and its two adjoints,
/// each a direct accumulation over [`for_each_term`].
fn conv_sum<T: Element>(g: &Geometry, x: &[T], w: &[T]) -> Vec<T> {
    let (pi, po) = (g.in_plane(), g.out_plane());
    let mut y = vec![T::zero(); g.batch * g.c_out * po];
    for_each_term(g, |b, o, i, out, inp, wf| {
        y[(b * g.c_out + o) * po + out] += w[wf] * x[(b * g.c_in + i) * pi + inp];
    });
    y
}

fn conv_sum_adjoint<T: Element>(g: &Geometry, dy: &[T], w: &[T]) -> Vec<T> {
    let (pi, po) = (g.in_plane(), g.out_plane());
    let mut dx = vec![T::zero(); g.batch * g.c_in * pi];
    for_each_term(g, |b, o, i, out, inp, wf| {
        dx[(b * g.c_in + i) * pi + inp] += w[wf] * dy[(b * g.c_out + o) * po + out];
    });
    dx
}

fn conv_sum_weight<T: Element>(g: &Geometry, x: &[T], dy: &[T]) -> Vec<T> {
    let (pi, po) = (g.in_plane(), g.out_plane());
    let mut dw = vec![T::zero(); g.c_out * g.c_in * g.kernel.iter().product::<usize>()];
    for_each_term(g, |b, o, i, out, inp, wf| {
        dw[wf] += dy[(b * g.c_out + o) * po + out] * x[(b * g.c_in + i) * pi + inp];
    });
    dw
}

fn channel_sums<T: Element>(dy: &[T], batch: usize, channels: usize) -> Vec<T> {
    let plane = dy.len() / (batch * channels).max(1);
    let mut sums = vec![T::zero(); channels];
    for (k, chunk) in dy.chunks(plane.max(1)).enumerate() {
        sums[k % channels] += chunk.iter().copied().sum::<T>();
    }
    sums
}

fn naive_conv_nd<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    p: &ConvParams<N>,
) -> Result<Tensor<T>> {
    let g = conv_geometry(op, x.shape(), weight.shape(), p)?;
    super::check_bias(op, bias, g.c_out)?;
    let mut y = conv_sum(&g, x.data(), weight.data());
    add_channel_bias(&mut y, bias, g.c_out, g.out_plane());
    Tensor::from_vec(&shape_of::<N>(g.batch, g.c_out, g.output), y)
}

fn naive_conv_transpose_nd<T: Element, const N: usize>(
    op: &'static str,
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    p: &ConvParams<N>,
) -> Result<Tensor<T>> {
    let g = conv_transpose_geometry(op, x.shape(), weight.shape(), p)?;
    super::check_bias(op, bias, g.c_in)?;
    let mut y = conv_sum_adjoint(&g, x.data(), weight.data());
    add_channel_bias(&mut y, bias, g.c_in, g.in_plane());
    Tensor::from_vec(&shape_of::<N>(g.batch, g.c_in, g.input), y)
}

fn add_channel_bias<T: Element>(
    y: &mut [T],
    bias: Option<&Tensor<T>>,
    channels: usize,
    plane: usize,
) {
    if let Some(bias) = bias {
        for (f, v) in y.iter_mut().enumerate() {
            *v += bias.data()[(f / plane) % channels];
        }
    }
}

/// Direct-loop [`conv2d`](super::conv2d).
pub fn naive_conv2d<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    params: &Conv2dParams,
) -> Result<Tensor<T>> {
    naive_conv_nd("naive_conv2d", x, weight, bias, params)
}

/// Direct-loop [`conv3d`](super::conv3d).
pub fn naive_conv3d<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    params: &Conv3dParams,
) -> Result<Tensor<T>> {
    naive_conv_nd("naive_conv3d", x, weight, bias, params)
}

/// Direct-loop [`conv_transpose2d`](super::conv_transpose2d) (scatter form).
pub fn naive_conv_transpose2d<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    params: &Conv2dParams,
) -> Result<Tensor<T>> {
    naive_conv_transpose_nd("naive_conv_transpose2d", x, weight, bias, params)
}

/// Direct-loop [`conv_transpose3d`](super::conv_transpose3d) (scatter form).
pub fn naive_conv_transpose3d<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    params: &Conv3dParams,
) -> Result<Tensor<T>> {
    naive_conv_transpose_nd("naive_conv_transpose3d", x, weight, bias, params)
}

/// Direct-loop [`conv3d_backward`](super::conv3d_backward): `(d_x, d_weight, d_bias)`.
pub fn naive_conv3d_backward<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    params: &Conv3dParams,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "naive_conv3d_backward";
    let g = conv_geometry(op, x.shape(), weight.shape(), params)?;
    super::check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<3>(g.batch, g.c_out, g.output),
    )?;
    let d_x = conv_sum_adjoint(&g, d_out.data(), weight.data());
    let d_w = conv_sum_weight(&g, x.data(), d_out.data());
    let d_b = channel_sums(d_out.data(), g.batch, g.c_out);
    Ok((
        Tensor::from_vec(x.shape(), d_x)?,
        Tensor::from_vec(weight.shape(), d_w)?,
        Tensor::from_vec(&[g.c_out], d_b)?,
    ))
}

/// Direct-loop [`conv_transpose3d_backward`](super::conv_transpose3d_backward):
/// `(d_x, d_weight, d_bias)`.
pub fn naive_conv_transpose3d_backward<T: Element>(
    x: &Tensor<T>,
    weight: &Tensor<T>,
    params: &Conv3dParams,
    d_out: &Tensor<T>,
) -> Result<(Tensor<T>, Tensor<T>, Tensor<T>)> {
    let op = "naive_conv_transpose3d_backward";
    let g = conv_transpose_geometry(op, x.shape(), weight.shape(), params)?;
    super::check_same(
        op,
        "d_out",
        d_out.shape(),
        &shape_of::<3>(g.batch, g.c_in, g.input),
    )?;
    let d_x = conv_sum(&g, d_out.data(), weight.data());
    let d_w = conv_sum_weight(&g, d_out.data(), x.data());
    let d_b = channel_sums(d_out.data(), g.batch, g.c_in);
    Ok((
        Tensor::from_vec(x.shape(), d_x)?,
        Tensor::from_vec(weight.shape(), d_w)?,
        Tensor::from_vec(&[g.c_in], d_b)?,
    ))
}
