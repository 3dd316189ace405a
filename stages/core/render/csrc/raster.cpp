// Tiled front-to-back Gaussian splat compositing on the CPU (OpenMP over 16x16 tiles),
// forward and hand-written backward.  Plain C ABI (called through ctypes on contiguous
// float32 buffers), no torch headers, so it builds in a couple of seconds.
//
// Semantics match stages/core/render/raster_torch.py exactly:
//   alpha = min(0.99, o * exp(power)), power = -0.5 (a dx^2 + c dy^2) - b dx dy, d = mean - pixel,
//   pixel centre (j + 0.5, i + 0.5); skipped when power > 0 or alpha < 1/255; a pixel stops at the
//   first splat that would take its transmittance below 1e-4 (that splat is not composited).
// Outputs: feat[p, c] = sum_i f_ic alpha_i T_i, T[p] final transmittance, ncon[p] = 1 + position
// (in the tile list) of the last composited splat.
//
// Backward walks each tile's list back to front, recovering T before splat i as T / (1 - alpha_i)
// from the final T (as 3DGS's CUDA backward does) and keeping S_c = sum over splats behind of
// f_c alpha T, so  dL/dalpha_i = sum_c g_c (f_ic T_i - S_c / (1 - alpha_i)) - gT T_final / (1 - alpha_i).
// Per-splat gradients of one (tile, splat) pair are summed locally into that pair's slot; the slots are
// then added into the per-splat gradients in list order by one thread, so the sums (hence a whole
// optimization run) do not depend on the thread count or on which thread ran which tile.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace {

constexpr int TILE = 16;
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_MIN = 1e-4f;

inline void set_threads(int n) {
#ifdef _OPENMP
  if (n > 0) omp_set_num_threads(n);
#else
  (void)n;
#endif
}

struct Tile {
  int x0, y0, x1, y1;  // pixel bounds, half-open
};

// Pixel columns [*x0, *x1) of row y where splat alpha can reach 1/255: the ellipse
// a dx^2 + 2 b dx dy + c dy^2 <= 2 ln(255 o) solved for dx (d = mean - pixel centre), widened by a
// small margin; clipped to [xa, xb).  The per-pixel alpha test still decides, so this only skips work.
inline void row_span(float mx, float dy, float ca, float cb, float cc, float q2, int xa, int xb, int* x0, int* x1) {
  const float disc = cb * cb * dy * dy - ca * (cc * dy * dy - q2);
  if (!(disc >= 0.0f)) {
    *x0 = *x1 = xa;
    return;
  }
  const float sq = std::sqrt(disc), inv = 1.0f / ca;
  const float dx_lo = (-cb * dy - sq) * inv, dx_hi = (-cb * dy + sq) * inv;
  // pixel centre px = x + 0.5 = mx - dx  =>  x in [mx - dx_hi - 0.5, mx - dx_lo - 0.5]
  const float lo = std::ceil(mx - dx_hi - 0.5f - 0.01f), hi = std::floor(mx - dx_lo - 0.5f + 0.01f);
  *x0 = std::max(xa, (int)std::min(std::max(lo, -1.0f), 1e9f));
  *x1 = std::min(xb, (int)std::min(std::max(hi + 1.0f, -1.0f), 1e9f));
  if (*x1 < *x0) *x1 = *x0;
}

inline float ellipse_q2(float o) { return 2.0f * std::log(std::max(o * 255.0f, 1.0f)) * 1.0001f + 1e-4f; }

inline Tile tile_bounds(int t, int tiles_x, int W, int H) {
  int tx = t % tiles_x, ty = t / tiles_x;
  return {tx * TILE, ty * TILE, std::min((tx + 1) * TILE, W), std::min((ty + 1) * TILE, H)};
}

}  // namespace

extern "C" {

// Binning, step 1.  From means2d (M, 2), extents (M, 2) and visible (M,) compute the inclusive
// pixel boxes rects (M, 4) int32 [x0, y0, x1, y1] (pixel j is in when its centre j + 0.5 is within
// mean +- extent; clamped to the image; x1 < x0 marks a culled splat) and the per-tile counts as
// offsets (n_tiles + 1) int64 (exclusive prefix sums).  Returns the number of (tile, splat) pairs.
int64_t tehor_bin_count(int M, const float* means2d, const float* extents, const uint8_t* visible, int W, int H,
                        int32_t* rects, int64_t* offsets) {
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int n_tiles = tiles_x * tiles_y;
  std::memset(offsets, 0, sizeof(int64_t) * (n_tiles + 1));
  for (int m = 0; m < M; ++m) {
    int32_t* r = rects + 4 * m;
    if (!visible[m]) {
      r[0] = r[1] = 0, r[2] = r[3] = -1;
      continue;
    }
    const float lim[2] = {(float)(W - 1), (float)(H - 1)};
    for (int a = 0; a < 2; ++a) {
      const float c = means2d[2 * m + a], e = extents[2 * m + a];
      r[a] = (int32_t)std::min(std::max(std::ceil(c - e - 0.5f), 0.0f), lim[a]);
      r[a + 2] = (int32_t)std::min(std::max(std::floor(c + e - 0.5f), 0.0f), lim[a]);
    }
    if (r[2] < r[0] || r[3] < r[1]) {  // the footprint holds no pixel centre: nothing to bin
      r[0] = r[1] = 0, r[2] = r[3] = -1;
      continue;
    }
    for (int ty = r[1] / TILE; ty <= r[3] / TILE; ++ty)
      for (int tx = r[0] / TILE; tx <= r[2] / TILE; ++tx) offsets[ty * tiles_x + tx + 1] += 1;
  }
  for (int t = 0; t < n_tiles; ++t) offsets[t + 1] += offsets[t];
  return offsets[n_tiles];
}

// Binning, step 2.  Visible splats sorted front to back by depth (stable LSD radix sort on the
// float bits, valid because depths are > 0; ties keep input order), then appended to their tiles,
// so every tile list is depth-sorted.
void tehor_bin_fill(int M, const int32_t* rects, const float* depths, int W, int H, const int64_t* offsets,
                    int32_t* lists) {
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  std::vector<uint32_t> key, key2;
  std::vector<int32_t> idx, idx2;
  key.reserve(M), idx.reserve(M);
  for (int m = 0; m < M; ++m) {
    const int32_t* r = rects + 4 * m;
    if (r[2] < r[0] || r[3] < r[1]) continue;
    uint32_t bits;
    std::memcpy(&bits, depths + m, 4);
    key.push_back(bits), idx.push_back(m);
  }
  const size_t n = key.size();
  key2.resize(n), idx2.resize(n);
  for (int shift = 0; shift < 32; shift += 11) {
    size_t count[2049] = {0};
    for (size_t i = 0; i < n; ++i) ++count[((key[i] >> shift) & 2047u) + 1];
    for (int b = 0; b < 2048; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(key[i] >> shift) & 2047u]++;
      key2[dst] = key[i], idx2[dst] = idx[i];
    }
    key.swap(key2), idx.swap(idx2);
  }
  std::vector<int64_t> cursor(offsets, offsets + tiles_x * tiles_y);
  for (size_t k = 0; k < n; ++k) {
    const int m = idx[k];
    const int32_t* r = rects + 4 * m;
    for (int ty = r[1] / TILE; ty <= r[3] / TILE; ++ty)
      for (int tx = r[0] / TILE; tx <= r[2] / TILE; ++tx) lists[cursor[ty * tiles_x + tx]++] = m;
  }
}

void tehor_forward(int W, int H, int C, const float* means2d, const float* conics, const float* opac,
                   const float* feats, const int32_t* rects, const int64_t* offsets, const int32_t* lists,
                   float* out_feat, float* out_T, int32_t* out_ncon, int nthreads) {
  set_threads(nthreads);
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int n_tiles = tiles_x * tiles_y;
#pragma omp parallel
  {
    std::vector<float> T(TILE * TILE), acc((size_t)TILE * TILE * C);
    std::vector<int32_t> ncon(TILE * TILE);
    std::vector<uint8_t> done(TILE * TILE);
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < n_tiles; ++t) {
      const Tile tb = tile_bounds(t, tiles_x, W, H);
      const int tw = tb.x1 - tb.x0, n_pix = tw * (tb.y1 - tb.y0);
      std::fill(T.begin(), T.end(), 1.0f);
      std::fill(acc.begin(), acc.end(), 0.0f);
      std::fill(ncon.begin(), ncon.end(), 0);
      std::fill(done.begin(), done.end(), 0);
      int n_done = 0;
      const int64_t begin = offsets[t], end = offsets[t + 1];
      for (int64_t k = begin; k < end && n_done < n_pix; ++k) {
        const int m = lists[k];
        const int32_t* r = rects + 4 * m;
        const int xa = std::max<int>(r[0], tb.x0), xb = std::min<int>(r[2] + 1, tb.x1);
        const int ya = std::max<int>(r[1], tb.y0), yb = std::min<int>(r[3] + 1, tb.y1);
        const float mx = means2d[2 * m], my = means2d[2 * m + 1];
        const float ca = conics[3 * m], cb = conics[3 * m + 1], cc = conics[3 * m + 2];
        const float o = opac[m];
        const float q2 = ellipse_q2(o);
        const float* f = feats + (size_t)m * C;
        for (int y = ya; y < yb; ++y) {
          const float dy = my - ((float)y + 0.5f);
          int x0, x1;
          row_span(mx, dy, ca, cb, cc, q2, xa, xb, &x0, &x1);
          for (int x = x0; x < x1; ++x) {
            const int p = (y - tb.y0) * tw + (x - tb.x0);
            if (done[p]) continue;
            const float dx = mx - ((float)x + 0.5f);
            const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            if (power > 0.0f) continue;
            const float alpha = std::min(ALPHA_MAX, o * std::exp(power));
            if (alpha < ALPHA_MIN) continue;
            const float test_T = T[p] * (1.0f - alpha);
            if (test_T < T_MIN) {
              done[p] = 1;
              ++n_done;
              continue;
            }
            const float w = alpha * T[p];
            float* a = acc.data() + (size_t)p * C;
            for (int c = 0; c < C; ++c) a[c] += f[c] * w;
            T[p] = test_T;
            ncon[p] = (int32_t)(k - begin + 1);
          }
        }
      }
      for (int y = tb.y0; y < tb.y1; ++y)
        for (int x = tb.x0; x < tb.x1; ++x) {
          const int p = (y - tb.y0) * tw + (x - tb.x0);
          const int64_t q = (int64_t)y * W + x;
          out_T[q] = T[p];
          out_ncon[q] = ncon[p];
          std::memcpy(out_feat + q * C, acc.data() + (size_t)p * C, sizeof(float) * C);
        }
    }
  }
}

// grad_feat (H*W, C), grad_T (H*W) in; gradient buffers (zeroed by the caller) out.
void tehor_backward(int W, int H, int C, const float* means2d, const float* conics, const float* opac,
                    const float* feats, const int32_t* rects, const int64_t* offsets, const int32_t* lists,
                    const float* final_T, const int32_t* ncon_img, const float* grad_feat, const float* grad_T,
                    float* g_means2d, float* g_conics, float* g_opac, float* g_feats, int nthreads) {
  set_threads(nthreads);
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int n_tiles = tiles_x * tiles_y;
  const int64_t n_pairs = offsets[n_tiles];
  const int P = 6 + C;  // per pair: means2d (2), conics (3), opacity (1), features (C)
  std::unique_ptr<float[]> pair_grad(new float[(size_t)std::max<int64_t>(n_pairs, 1) * P]);
  std::vector<uint8_t> pair_used((size_t)n_pairs, 0);
#pragma omp parallel
  {
    std::vector<float> T(TILE * TILE), Tf(TILE * TILE), gT(TILE * TILE);
    std::vector<float> S((size_t)TILE * TILE * C), G((size_t)TILE * TILE * C), gf(C);
    std::vector<int32_t> ncon(TILE * TILE);
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < n_tiles; ++t) {
      const Tile tb = tile_bounds(t, tiles_x, W, H);
      const int tw = tb.x1 - tb.x0;
      int max_n = 0;
      for (int y = tb.y0; y < tb.y1; ++y)
        for (int x = tb.x0; x < tb.x1; ++x) {
          const int p = (y - tb.y0) * tw + (x - tb.x0);
          const int64_t q = (int64_t)y * W + x;
          T[p] = Tf[p] = final_T[q];
          gT[p] = grad_T[q];
          ncon[p] = ncon_img[q];
          max_n = std::max(max_n, ncon[p]);
          std::memcpy(G.data() + (size_t)p * C, grad_feat + q * C, sizeof(float) * C);
          std::fill(S.begin() + (size_t)p * C, S.begin() + (size_t)(p + 1) * C, 0.0f);
        }
      const int64_t begin = offsets[t];
      for (int64_t k = begin + max_n - 1; k >= begin; --k) {
        const int rank = (int)(k - begin);
        const int m = lists[k];
        const int32_t* r = rects + 4 * m;
        const int xa = std::max<int>(r[0], tb.x0), xb = std::min<int>(r[2] + 1, tb.x1);
        const int ya = std::max<int>(r[1], tb.y0), yb = std::min<int>(r[3] + 1, tb.y1);
        const float mx = means2d[2 * m], my = means2d[2 * m + 1];
        const float ca = conics[3 * m], cb = conics[3 * m + 1], cc = conics[3 * m + 2];
        const float o = opac[m];
        const float q2 = ellipse_q2(o);
        const float* f = feats + (size_t)m * C;
        float gmx = 0, gmy = 0, gca = 0, gcb = 0, gcc = 0, go = 0;
        std::fill(gf.begin(), gf.end(), 0.0f);
        bool touched = false;
        for (int y = ya; y < yb; ++y) {
          const float dy = my - ((float)y + 0.5f);
          int x0, x1;
          row_span(mx, dy, ca, cb, cc, q2, xa, xb, &x0, &x1);
          for (int x = x0; x < x1; ++x) {
            const int p = (y - tb.y0) * tw + (x - tb.x0);
            if (rank >= ncon[p]) continue;
            const float dx = mx - ((float)x + 0.5f);
            const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
            if (power > 0.0f) continue;
            const float gauss = std::exp(power);
            const float raw = o * gauss;
            const float alpha = std::min(ALPHA_MAX, raw);
            if (alpha < ALPHA_MIN) continue;
            touched = true;
            const float one_m = 1.0f - alpha;
            const float Tb = T[p] / one_m;  // transmittance before this splat
            const float w = alpha * Tb;
            const float* g = G.data() + (size_t)p * C;
            float* s = S.data() + (size_t)p * C;
            float dalpha = -gT[p] * Tf[p] / one_m;
            for (int c = 0; c < C; ++c) {
              gf[c] += w * g[c];
              dalpha += g[c] * (f[c] * Tb - s[c] / one_m);
              s[c] += f[c] * w;
            }
            T[p] = Tb;
            if (raw < ALPHA_MAX) {  // alpha was not clamped
              go += gauss * dalpha;
              const float dpower = raw * dalpha;
              gmx += dpower * -(ca * dx + cb * dy);
              gmy += dpower * -(cb * dx + cc * dy);
              gca += dpower * -0.5f * dx * dx;
              gcb += dpower * -dx * dy;
              gcc += dpower * -0.5f * dy * dy;
            }
          }
        }
        if (!touched) continue;
        float* slot = pair_grad.get() + (size_t)k * P;
        slot[0] = gmx, slot[1] = gmy, slot[2] = gca, slot[3] = gcb, slot[4] = gcc, slot[5] = go;
        for (int c = 0; c < C; ++c) slot[6 + c] = gf[c];
        pair_used[(size_t)k] = 1;
      }
    }
  }
  for (int64_t k = 0; k < n_pairs; ++k) {  // fixed order: deterministic sums
    if (!pair_used[(size_t)k]) continue;
    const int m = lists[k];
    const float* slot = pair_grad.get() + (size_t)k * P;
    g_means2d[2 * m] += slot[0];
    g_means2d[2 * m + 1] += slot[1];
    g_conics[3 * m] += slot[2];
    g_conics[3 * m + 1] += slot[3];
    g_conics[3 * m + 2] += slot[4];
    g_opac[m] += slot[5];
    float* gfm = g_feats + (size_t)m * C;
    for (int c = 0; c < C; ++c) gfm[c] += slot[6 + c];
  }
}

}  // extern "C"
