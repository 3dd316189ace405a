// Fused per-Gaussian projection (forward + hand-written backward) for the 'cpu' backend.
// Mirrors stages/core/render/project.py::project (the torch reference) operation for operation:
// camera transform, quaternion -> rotation, 3D smoothing filter with opacity compensation,
// FoV-clamped EWA Jacobian, 2D Mip filter (or 3DGS dilation), conic, opacity-aware footprint.
// Colours and the depth feature stay in torch.  OpenMP over Gaussians; float32 in/out, the
// arithmetic is done in double so the result is at least as accurate as the float32 reference.

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace {

constexpr double MIP_VAR = 0.1, DILATION = 0.3, ALPHA_MIN = 1.0 / 255.0, MARGIN = 1e-3, RATIO_MIN = 2.5e-5;

struct Cam {
  double R[9], t[3], fx, fy, cx, cy, lxp, lxn, lyp, lyn, near;
  int W, H;
};

Cam make_cam(const float* viewmat, const float* K, int W, int H, float near) {
  Cam c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = viewmat[4 * i + j];
    c.t[i] = viewmat[4 * i + 3];
  }
  c.fx = K[0], c.fy = K[4], c.cx = K[2], c.cy = K[5];
  c.lxp = (W - c.cx) / c.fx + 0.3 * W / c.fx;
  c.lxn = c.cx / c.fx + 0.3 * W / c.fx;
  c.lyp = (H - c.cy) / c.fy + 0.3 * H / c.fy;
  c.lyn = c.cy / c.fy + 0.3 * H / c.fy;
  c.near = near, c.W = W, c.H = H;
  return c;
}

void rotmat(const double q[4], double R[9]) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

// Everything the backward needs, recomputed per Gaussian.
struct Fwd {
  double p[3], qn[4], qnorm, Rq[9], s2raw[3], s2[3], sig, comp3, tx, ty, tx_raw, ty_raw;
  double J[6], JR[6], A[6], a, b, c, ap, cp, det, det_raw, ratio, comp2, opac;
  bool front;
};

void forward_one(const Cam& cam, const float* m, const float* q, const float* ls, float logit, const float* f3d,
                 bool mip, Fwd& F) {
  for (int i = 0; i < 3; ++i)
    F.p[i] = cam.R[3 * i] * m[0] + cam.R[3 * i + 1] * m[1] + cam.R[3 * i + 2] * m[2] + cam.t[i];
  F.front = F.p[2] > cam.near;
  const double z = F.front ? F.p[2] : 1.0;  // placeholder keeps culled values finite
  F.qnorm = std::max(std::sqrt((double)q[0] * q[0] + (double)q[1] * q[1] + (double)q[2] * q[2] + (double)q[3] * q[3]), 1e-12);
  for (int i = 0; i < 4; ++i) F.qn[i] = q[i] / F.qnorm;
  rotmat(F.qn, F.Rq);
  F.sig = 1.0 / (1.0 + std::exp(-(double)logit));
  F.comp3 = 1.0;
  double log_comp3 = 0.0;
  for (int k = 0; k < 3; ++k) {
    F.s2raw[k] = std::exp(2.0 * (double)ls[k]);
    F.s2[k] = F.s2raw[k] + (f3d ? (double)*f3d : 0.0);
    if (f3d) log_comp3 += (double)ls[k] - 0.5 * std::log(F.s2[k]);
  }
  if (f3d) F.comp3 = std::exp(log_comp3);
  F.tx_raw = F.p[0] / z, F.ty_raw = F.p[1] / z;
  F.tx = std::min(std::max(F.tx_raw, -cam.lxn), cam.lxp);
  F.ty = std::min(std::max(F.ty_raw, -cam.lyn), cam.lyp);
  F.J[0] = cam.fx / z, F.J[1] = 0, F.J[2] = -cam.fx * F.tx / z;
  F.J[3] = 0, F.J[4] = cam.fy / z, F.J[5] = -cam.fy * F.ty / z;
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j) {
      double s = 0;
      for (int l = 0; l < 3; ++l) s += F.J[3 * i + l] * cam.R[3 * l + j];
      F.JR[3 * i + j] = s;
    }
  for (int i = 0; i < 2; ++i)
    for (int k = 0; k < 3; ++k) {
      double s = 0;
      for (int j = 0; j < 3; ++j) s += F.JR[3 * i + j] * F.Rq[3 * j + k];
      F.A[3 * i + k] = s;
    }
  F.a = F.b = F.c = 0;
  for (int k = 0; k < 3; ++k) {
    F.a += F.A[k] * F.A[k] * F.s2[k];
    F.b += F.A[k] * F.A[3 + k] * F.s2[k];
    F.c += F.A[3 + k] * F.A[3 + k] * F.s2[k];
  }
  const double eps = mip ? MIP_VAR : DILATION;
  F.ap = F.a + eps, F.cp = F.c + eps;
  F.det = F.ap * F.cp - F.b * F.b;
  F.comp2 = 1.0;
  if (mip) {
    F.det_raw = F.a * F.c - F.b * F.b;
    F.ratio = F.det_raw / F.det;
    F.comp2 = std::sqrt(std::max(F.ratio, RATIO_MIN));
  }
  F.opac = F.sig * F.comp3 * F.comp2;
}

}  // namespace

extern "C" {

void tehor_project_forward(int N, const float* means, const float* quats, const float* log_scales,
                           const float* logits, const float* filter3d, const float* viewmat, const float* K, int W,
                           int H, float near, int mip, float* means2d, float* conics, float* opac, float* depth,
                           float* extents, uint8_t* visible, int nthreads) {
  const Cam cam = make_cam(viewmat, K, W, H, near);
#pragma omp parallel for schedule(static) num_threads(nthreads > 0 ? nthreads : 1)
  for (int n = 0; n < N; ++n) {
    Fwd F;
    forward_one(cam, means + 3 * n, quats + 4 * n, log_scales + 3 * n, logits[n], filter3d ? filter3d + n : nullptr,
                mip != 0, F);
    const double z = F.front ? F.p[2] : 1.0;
    const double mx = cam.fx * F.p[0] / z + cam.cx, my = cam.fy * F.p[1] / z + cam.cy;
    means2d[2 * n] = (float)mx, means2d[2 * n + 1] = (float)my;
    conics[3 * n] = (float)(F.cp / F.det), conics[3 * n + 1] = (float)(-F.b / F.det), conics[3 * n + 2] = (float)(F.ap / F.det);
    opac[n] = (float)F.opac;
    depth[n] = (float)z;
    const double r = std::sqrt(2.0 * std::log(std::max(F.opac / ALPHA_MIN, 1.0)));
    const double ex = r * std::sqrt(std::max(F.ap, 0.0)) + MARGIN, ey = r * std::sqrt(std::max(F.cp, 0.0)) + MARGIN;
    extents[2 * n] = (float)ex, extents[2 * n + 1] = (float)ey;
    bool vis = F.front && F.opac >= ALPHA_MIN && F.det > 0;
    vis = vis && (mx + ex > 0.5) && (mx - ex < W - 0.5) && (my + ey > 0.5) && (my - ey < H - 0.5);
    vis = vis && std::isfinite(mx) && std::isfinite(my) && std::isfinite(ex) && std::isfinite(ey);
    visible[n] = vis ? 1 : 0;
  }
}

// Gradients of (means2d, conics, opac) -> (means, quats, log_scales, logits); culled Gaussians get 0.
void tehor_project_backward(int N, const float* means, const float* quats, const float* log_scales,
                            const float* logits, const float* filter3d, const float* viewmat, const float* K, int W,
                            int H, float near, int mip, const float* g_means2d, const float* g_conics,
                            const float* g_opac, float* g_means, float* g_quats, float* g_log_scales, float* g_logits,
                            int nthreads) {
  const Cam cam = make_cam(viewmat, K, W, H, near);
#pragma omp parallel for schedule(static) num_threads(nthreads > 0 ? nthreads : 1)
  for (int n = 0; n < N; ++n) {
    for (int i = 0; i < 3; ++i) g_means[3 * n + i] = 0, g_log_scales[3 * n + i] = 0;
    for (int i = 0; i < 4; ++i) g_quats[4 * n + i] = 0;
    g_logits[n] = 0;
    Fwd F;
    forward_one(cam, means + 3 * n, quats + 4 * n, log_scales + 3 * n, logits[n], filter3d ? filter3d + n : nullptr,
                mip != 0, F);
    const double z = F.front ? F.p[2] : 1.0;
    double gp[3] = {0, 0, 0};
    // opacity = sig * comp3 * comp2
    const double go = g_opac[n];
    g_logits[n] = (float)(go * F.comp3 * F.comp2 * F.sig * (1 - F.sig));
    const double g_comp3 = go * F.sig * F.comp2, g_comp2 = go * F.sig * F.comp3;
    // conic = (c', -b, a') / det
    const double g1 = g_conics[3 * n], g2 = g_conics[3 * n + 1], g3 = g_conics[3 * n + 2];
    const double id = 1.0 / F.det, id2 = id * id;
    const double gdet = -(g1 * F.cp - g2 * F.b + g3 * F.ap) * id2;
    double ga = g3 * id + gdet * F.cp;
    double gc = g1 * id + gdet * F.ap;
    double gb = -g2 * id + gdet * (-2 * F.b);
    if (mip && F.ratio >= RATIO_MIN) {
      const double gr = g_comp2 * 0.5 / F.comp2;
      ga += gr * (F.c * F.det - F.det_raw * F.cp) * id2;
      gc += gr * (F.a * F.det - F.det_raw * F.ap) * id2;
      gb += gr * (-2 * F.b * F.det + 2 * F.b * F.det_raw) * id2;
    }
    // a, b, c from A (2x3) and s2
    double gA[6], gs2[3];
    for (int k = 0; k < 3; ++k) {
      const double a0 = F.A[k], a1 = F.A[3 + k], s = F.s2[k];
      gA[k] = 2 * ga * a0 * s + gb * a1 * s;
      gA[3 + k] = 2 * gc * a1 * s + gb * a0 * s;
      gs2[k] = ga * a0 * a0 + gb * a0 * a1 + gc * a1 * a1;
    }
    for (int k = 0; k < 3; ++k) {
      double gls = gs2[k] * 2 * F.s2raw[k];
      if (filter3d) gls += g_comp3 * F.comp3 * (double)filter3d[n] / F.s2[k];
      g_log_scales[3 * n + k] = (float)gls;
    }
    // A = JR Rq
    double gJR[6], gRq[9];
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j) {
        double s = 0;
        for (int k = 0; k < 3; ++k) s += gA[3 * i + k] * F.Rq[3 * j + k];
        gJR[3 * i + j] = s;
      }
    for (int j = 0; j < 3; ++j)
      for (int k = 0; k < 3; ++k) gRq[3 * j + k] = F.JR[j] * gA[k] + F.JR[3 + j] * gA[3 + k];
    // JR = J Rw
    double gJ[6];
    for (int i = 0; i < 2; ++i)
      for (int l = 0; l < 3; ++l) {
        double s = 0;
        for (int j = 0; j < 3; ++j) s += gJR[3 * i + j] * cam.R[3 * l + j];
        gJ[3 * i + l] = s;
      }
    if (F.front) {
      const double z2 = z * z;
      gp[2] += gJ[0] * (-cam.fx / z2) + gJ[2] * (cam.fx * F.tx / z2) + gJ[4] * (-cam.fy / z2) + gJ[5] * (cam.fy * F.ty / z2);
      const double gtx = gJ[2] * (-cam.fx / z), gty = gJ[5] * (-cam.fy / z);
      if (F.tx_raw >= -cam.lxn && F.tx_raw <= cam.lxp) gp[0] += gtx / z, gp[2] -= gtx * F.p[0] / z2;
      if (F.ty_raw >= -cam.lyn && F.ty_raw <= cam.lyp) gp[1] += gty / z, gp[2] -= gty * F.p[1] / z2;
      const double gm0 = g_means2d[2 * n], gm1 = g_means2d[2 * n + 1];
      gp[0] += gm0 * cam.fx / z, gp[2] -= gm0 * cam.fx * F.p[0] / z2;
      gp[1] += gm1 * cam.fy / z, gp[2] -= gm1 * cam.fy * F.p[1] / z2;
    }
    for (int i = 0; i < 3; ++i)
      g_means[3 * n + i] = (float)(cam.R[i] * gp[0] + cam.R[3 + i] * gp[1] + cam.R[6 + i] * gp[2]);
    // rotation matrix from the normalised quaternion
    const double w = F.qn[0], x = F.qn[1], y = F.qn[2], zq = F.qn[3];
    const double* g = gRq;
    double gq[4];
    gq[0] = 2 * (-zq * g[1] + y * g[2] + zq * g[3] - x * g[5] - y * g[6] + x * g[7]);
    gq[1] = 2 * (y * g[1] + zq * g[2] + y * g[3] - 2 * x * g[4] - w * g[5] + zq * g[6] + w * g[7] - 2 * x * g[8]);
    gq[2] = 2 * (-2 * y * g[0] + x * g[1] + w * g[2] + x * g[3] + zq * g[5] - w * g[6] + zq * g[7] - 2 * y * g[8]);
    gq[3] = 2 * (-2 * zq * g[0] - w * g[1] + x * g[2] + w * g[3] - 2 * zq * g[4] + y * g[5] + x * g[6] + y * g[7]);
    const double dot = gq[0] * F.qn[0] + gq[1] * F.qn[1] + gq[2] * F.qn[2] + gq[3] * F.qn[3];
    for (int i = 0; i < 4; ++i) g_quats[4 * n + i] = (float)((gq[i] - F.qn[i] * dot) / F.qnorm);
  }
}

}  // extern "C"
