/* dgtorch's native CPU kernels: the containers' inserts, Deep-Grid's in-cell roulette and
 * the Cartesian grid's cell index.
 *
 * Each kernel is the sequential rule itself, one row after another, on the containers'
 * own storage. The torch code in dgtorch/containers and dgtorch/selection computes the
 * same result with batched tensor ops; these loops exist because on a CPU the batched
 * form costs ~20 tensor ops of ~10 us each per call, where the loop over a few thousand
 * rows costs tens of microseconds. Given the same inputs (random numbers included) both
 * give bit-identical results, which tests/test_native.py checks.
 *
 * Conventions (set by dgtorch/native/__init__.py, which checks them before each call):
 * contiguous arrays; cells are flat ids, -1 for a descriptor outside the grid; counts
 * are int64; the bool outputs are uint8.
 * Build with -ffp-contract=off: the float operations must round as torch's do.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Rows ahead whose random addresses are prefetched: the containers outgrow the L2 cache. */
#define PREFETCH 16

/* A row is valid when its descriptor has a cell (cells[i] >= 0) and its fitness and
 * genotype are finite; an invalid row counts in rejected[replication[i]] (replication
 * NULL: a single run). Valid rows' cells are flat: replication * num_cells + cell. */
static int finite_row(const void *row, int64_t width, int is_double) {
    for (int64_t g = 0; g < width; g++)
        if (!(is_double ? isfinite(((const double *)row)[g]) : isfinite(((const float *)row)[g]))) return 0;
    return 1;
}
#define ROW_IS_VALID(T)                                                                    \
    (cells[i] >= 0 && isfinite(fitness[i]) &&                                              \
     finite_row(genotypes + i * genotype_dim, genotype_dim, sizeof(T) == sizeof(double)))
#define REJECT() (rejected[replication ? replication[i] : 0] += 1)

/* Before any write: every cell id must be -1 or lie in [0, num_cells). A bad id (a custom
 * grid's bug) returns its row + 1 and leaves the container untouched; 0 means done. */
#define CHECK_CELLS()                                                                      \
    for (int64_t i = 0; i < n; i++)                                                        \
        if (cells[i] < -1 || cells[i] >= num_cells) return i + 1;

/* Deep-Grid insert: a valid row appends to its cell while the cell has a free slot,
 * else replaces slot random_slots[i]; among rows aimed at one slot, the latest remains.
 *
 * writer (slots,) int32 is -1 on entry and left at -1. target (B,) is workspace.
 * survived[i]: row i is in the container after the call. first_arrival[i]: row i is the
 * first arrival of the batch to a cell that was empty before it. */
#define DEEP_GRID_INSERT(NAME, T)                                                          \
    int64_t NAME(int64_t n, int64_t num_cells, int64_t depth, int64_t genotype_dim,        \
                 int64_t descriptor_dim,                                                   \
              const int64_t *cells, const int64_t *replication, const int64_t *random_slots,\
              const T *genotypes, const T *fitness, const T *descriptors,                  \
              int64_t *counts, int32_t *writer, int64_t *target,                           \
              T *store_genotypes, T *store_fitness, T *store_descriptors,                  \
              uint8_t *valid, int64_t *rejected, uint8_t *survived, uint8_t *first_arrival) {\
        CHECK_CELLS();                                                                     \
        for (int64_t i = 0; i < n; i++) {                                                  \
            if (i + PREFETCH < n) {                                                        \
                int64_t p = cells[i + PREFETCH] >= 0 ? cells[i + PREFETCH] : 0;            \
                __builtin_prefetch(writer + p * depth + random_slots[i + PREFETCH], 1);    \
                __builtin_prefetch(counts + p, 1);                                         \
            }                                                                              \
            first_arrival[i] = 0;                                                          \
            valid[i] = ROW_IS_VALID(T);                                                    \
            if (!valid[i]) { REJECT(); target[i] = -1; continue; }                         \
            int64_t cell = cells[i], count = counts[cell], slot;                           \
            if (count < depth) {                                                           \
                slot = count;                                                              \
                counts[cell] = count + 1;                                                  \
                first_arrival[i] = count == 0;                                             \
            } else {                                                                       \
                slot = random_slots[i];                                                    \
            }                                                                              \
            target[i] = cell * depth + slot;                                               \
            writer[target[i]] = (int32_t)i;                                                \
        }                                                                                  \
        /* Exactly one row per touched slot sees itself as the writer: it copies its      \
         * values and resets the slot's entry; rows checked later see -1, not themselves. */\
        for (int64_t i = 0; i < n; i++) {                                                  \
            if (i + PREFETCH < n && target[i + PREFETCH] >= 0) {                           \
                int64_t p = target[i + PREFETCH];                                          \
                __builtin_prefetch(store_genotypes + p * genotype_dim, 1);                 \
                __builtin_prefetch(store_fitness + p, 1);                                  \
                __builtin_prefetch(store_descriptors + p * descriptor_dim, 1);             \
            }                                                                              \
            int64_t t = target[i];                                                         \
            survived[i] = t >= 0 && writer[t] == (int32_t)i;                               \
            if (!survived[i]) continue;                                                    \
            writer[t] = -1;                                                                \
            for (int64_t g = 0; g < genotype_dim; g++)                                     \
                store_genotypes[t * genotype_dim + g] = genotypes[i * genotype_dim + g];   \
            store_fitness[t] = fitness[i];                                                 \
            for (int64_t g = 0; g < descriptor_dim; g++)                                   \
                store_descriptors[t * descriptor_dim + g] = descriptors[i * descriptor_dim + g];\
        }                                                                                  \
        return 0;                                                                          \
    }

/* MAP-Elites insert (depth 1, slot == cell): a valid row takes its cell if the cell is
 * empty or the row is strictly better than the current elite (earlier rows of the batch
 * included).
 *
 * writer (cells,) int32 is -1 on entry and left at -1. survived[i]: row i is the cell's
 * elite after the call. newly_filled[i]: survived, and the cell was empty before the call. */
#define MAP_ELITES_INSERT(NAME, T)                                                         \
    int64_t NAME(int64_t n, int64_t num_cells, int64_t genotype_dim, int64_t descriptor_dim,\
              const int64_t *cells, const int64_t *replication,                            \
              const T *genotypes, const T *fitness, const T *descriptors,                  \
              int64_t *counts, int32_t *writer,                                            \
              T *store_genotypes, T *store_fitness, T *store_descriptors,                  \
              uint8_t *valid, int64_t *rejected, uint8_t *survived, uint8_t *newly_filled) {\
        CHECK_CELLS();                                                                     \
        for (int64_t i = 0; i < n; i++) {                                                  \
            newly_filled[i] = 0;                                                           \
            valid[i] = ROW_IS_VALID(T);                                                    \
            if (!valid[i]) { REJECT(); continue; }                                         \
            int64_t cell = cells[i];                                                       \
            int32_t previous = writer[cell];                                               \
            if (counts[cell] == 0) {                                                       \
                newly_filled[i] = 1;                                                       \
                counts[cell] = 1;                                                          \
            } else if (fitness[i] > store_fitness[cell]) {                                 \
                newly_filled[i] = previous >= 0 ? newly_filled[previous] : 0;              \
            } else {                                                                       \
                continue;                                                                  \
            }                                                                              \
            store_fitness[cell] = fitness[i];                                              \
            writer[cell] = (int32_t)i;                                                     \
        }                                                                                  \
        for (int64_t i = 0; i < n; i++) {                                                  \
            int64_t cell = cells[i];                                                       \
            survived[i] = valid[i] && writer[cell] == (int32_t)i;                          \
            newly_filled[i] = survived[i] && newly_filled[i];                              \
        }                                                                                  \
        for (int64_t i = 0; i < n; i++) {                                                  \
            if (!survived[i]) continue;                                                    \
            int64_t cell = cells[i];                                                       \
            writer[cell] = -1;                                                             \
            for (int64_t g = 0; g < genotype_dim; g++)                                     \
                store_genotypes[cell * genotype_dim + g] = genotypes[i * genotype_dim + g];\
            for (int64_t g = 0; g < descriptor_dim; g++)                                   \
                store_descriptors[cell * descriptor_dim + g] = descriptors[i * descriptor_dim + g];\
        }                                                                                  \
        return 0;                                                                          \
    }

/* Deep-Grid's in-cell roulette, read straight from the container: for row i, cell
 * cells[i] with count k, P(slot j) = (f_j - min f) / sum (f - min f) over its k members.
 *
 * The arithmetic is torch's inverse-CDF draw in dgtorch.selection.roulette_slots step for
 * step: f - min in T, the prefix sums accumulated in double and rounded to T at each
 * step (torch's CPU cumsum), x = min(u * total, nextafter(total, 0)) in T, the slot is
 * the first prefix sum above x; a cell with total <= 0 (all members equal) or no member
 * takes (int64)(u * k).
 *
 * The min and the prefix sums are chains of dependent operations; LANES rows advance
 * together so that their chains overlap. work holds LANES * depth prefix sums. */
#define LANES 4
#define ROULETTE(NAME, T, NEXTAFTER)                                                       \
    void NAME(int64_t n, int64_t depth, const int64_t *cells, const T *store_fitness,      \
              const int64_t *counts, const T *u, int64_t *slots, T *work) {                \
        for (int64_t i0 = 0; i0 < n; i0 += LANES) {                                        \
            /* The rows are random cells: ask for those of a later block now. */           \
            for (int64_t p = i0 + PREFETCH; p < i0 + PREFETCH + LANES && p < n; p++) {      \
                const char *row = (const char *)(store_fitness + cells[p] * depth);         \
                for (int64_t b = 0; b < depth * (int64_t)sizeof(T); b += 64)               \
                    __builtin_prefetch(row + b);                                           \
            }                                                                              \
            const T *f[LANES];                                                             \
            int64_t k[LANES], kmax = 0;                                                    \
            T low[LANES];                                                                  \
            double sum[LANES];                                                             \
            for (int r = 0; r < LANES; r++) {                                              \
                int64_t cell = i0 + r < n ? cells[i0 + r] : -1;                            \
                k[r] = cell >= 0 ? counts[cell] : 0;                                       \
                f[r] = store_fitness + (cell >= 0 ? cell * depth : 0);                     \
                low[r] = INFINITY;                                                         \
                sum[r] = 0.0;                                                              \
                kmax = k[r] > kmax ? k[r] : kmax;                                          \
            }                                                                              \
            for (int64_t j = 0; j < kmax; j++)                                             \
                for (int r = 0; r < LANES; r++)                                            \
                    if (j < k[r] && f[r][j] < low[r]) low[r] = f[r][j];                    \
            for (int64_t j = 0; j < kmax; j++)                                             \
                for (int r = 0; r < LANES; r++)                                            \
                    if (j < k[r]) {                                                        \
                        sum[r] += (double)(T)(f[r][j] - low[r]);                           \
                        work[r * depth + j] = (T)sum[r];                                   \
                    }                                                                      \
            for (int r = 0; r < LANES && i0 + r < n; r++) {                                \
                int64_t i = i0 + r;                                                        \
                const T *cdf = work + r * depth;                                           \
                T total = k[r] > 0 ? cdf[k[r] - 1] : (T)NAN;                               \
                if (!(total > 0)) {                                                        \
                    slots[i] = (int64_t)(u[i] * (T)k[r]);                                  \
                    continue;                                                              \
                }                                                                          \
                T x = u[i] * total, below = NEXTAFTER(total, (T)0);                        \
                if (below < x) x = below;                                                  \
                int64_t j = 0;                                                             \
                while (j < k[r] - 1 && !(cdf[j] > x)) j++;                                 \
                slots[i] = j;                                                              \
            }                                                                              \
        }                                                                                  \
    }

/* CartesianGrid.index: per axis x * scale, then floor(. + 0.5) ("round" binning) or
 * min(floor(.), last) ("floor" binning), in T as torch computes it; the cell is the sum of
 * coordinate * stride, or -1 when an entry lies outside [0, 1] or is NaN. */
#define CARTESIAN_INDEX(NAME, T, FLOOR)                                                    \
    void NAME(int64_t n, int64_t dim, const T *descriptors, const T *scale, const T *last, \
              const int64_t *strides, int64_t round_binning, int64_t *cells) {             \
        for (int64_t i = 0; i < n; i++) {                                                  \
            int64_t cell = 0, inside = 1;                                                  \
            for (int64_t k = 0; k < dim; k++) {                                            \
                T x = descriptors[i * dim + k];                                            \
                if (!(x >= 0 && x <= 1)) { inside = 0; break; }                            \
                T scaled = x * scale[k], coord;                                            \
                if (round_binning) {                                                       \
                    coord = FLOOR(scaled + (T)0.5);                                        \
                } else {                                                                   \
                    coord = FLOOR(scaled);                                                 \
                    if (last[k] < coord) coord = last[k];                                  \
                }                                                                          \
                cell += (int64_t)coord * strides[k];                                       \
            }                                                                              \
            cells[i] = inside ? cell : -1;                                                 \
        }                                                                                  \
    }

/* ---------------------------------------------------------------- adaptive sampling
 * Adaptive sampling without drift (docs/variants.md; tests/qd_oracles.py holds the rule as
 * a sequential program), for a Cartesian grid. An offspring only ever touches the cell of
 * its first descriptor, so the offspring of one cell form a lane, run in arrival order,
 * and lanes are independent. Samples are keyed by (uid, sample number) and come from a
 * table the caller fills; a lane that needs one it does not find stops, and records it
 * (with the next ones it will likely need) as a request. The caller evaluates the
 * requests, adds them to the table and calls again, until no lane is left waiting. Every
 * sample the sequential protocol takes is counted once, whichever call computed it.
 *
 * Storage is the AdaptiveGrid's, flat over slots: members sorted by mean fitness, best
 * first; empty slots hold genotype 0, uid -1, 0 samples, zero sums, NaN fitness and zero
 * descriptors. Sums are in double and the stored means are (T)(sum / n), as in torch. */

#define SAMPLE_BITS 24
enum { A_START = 0, A_LOOP = 1, A_CHALLENGE = 2, A_DONE = 3 };

static inline uint64_t mix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

/* Slot of (uid, k) in the open-addressing table (keys -1 where free), or -1. */
static inline int64_t table_find(int64_t mask, const int64_t *h_key, int64_t uid, int64_t k) {
    int64_t key = (uid << SAMPLE_BITS) + k;
    for (int64_t h = (int64_t)(mix64((uint64_t)key) & (uint64_t)mask);; h = (h + 1) & mask) {
        if (h_key[h] == key) return h;
        if (h_key[h] == -1) return -1;
    }
}

void sample_table_insert(int64_t n, int64_t d, int64_t mask, const int64_t *uid, const int64_t *k,
                         const double *f, const double *bd, const uint8_t *ok,
                         int64_t *h_key, double *h_f, double *h_bd, uint8_t *h_ok) {
    for (int64_t i = 0; i < n; i++) {
        int64_t key = (uid[i] << SAMPLE_BITS) + k[i];
        int64_t h = (int64_t)(mix64((uint64_t)key) & (uint64_t)mask);
        while (h_key[h] != -1 && h_key[h] != key) h = (h + 1) & mask;
        h_key[h] = key;
        h_f[h] = f[i];
        for (int64_t e = 0; e < d; e++) h_bd[h * d + e] = bd[i * d + e];
        h_ok[h] = ok[i];
    }
}

#define ADAPTIVE_ADVANCE(NAME, T)                                                          \
    int64_t NAME(int64_t n_lanes, int64_t depth, int64_t G, int64_t d, int64_t max_burst,  \
                 int64_t speculate, const int64_t *lane_start, const int64_t *lane_end, int64_t *lane_pos,    \
                 const int64_t *queue,                                                     \
                 const T *x_geno, const int64_t *x_uid, int64_t *x_n, double *x_sumf,      \
                 double *x_sumbd, uint8_t *x_dead, const int64_t *x_cell,                  \
                 const int64_t *x_rep, int64_t *x_burst, int64_t *x_phase,                 \
                 int64_t *evals, int64_t *rejected,                                        \
                 int64_t *counts, T *s_geno, T *s_fit, T *s_desc, int64_t *s_uid,          \
                 int64_t *s_n, double *s_sumf, double *s_sumbd,                            \
                 int64_t h_mask, const int64_t *h_key, const double *h_f,                  \
                 const double *h_bd, const uint8_t *h_ok,                                  \
                 int64_t req_cap, int64_t *req_uid, int64_t *req_k, int64_t *req_src,      \
                 int64_t *w_order, T *w_geno, int64_t *w_uid, int64_t *w_n,                \
                 double *w_sumf, double *w_sumbd) {                                        \
        int64_t nreq = 0;                                                                  \
        /* a request: sample k of uid, whose genotype is offspring src or slot -(src+1) */ \
        for (int64_t lane = 0; lane < n_lanes; lane++) {                                   \
            while (lane_pos[lane] < lane_end[lane]) {                                      \
                int64_t j = queue[lane_pos[lane]], c = x_cell[j], r = x_rep[j];            \
                double *xbd = x_sumbd + j * d;                                             \
                int64_t phase = x_phase[j];                                                \
                int finished = 0, blocked = 0;                                             \
                if (phase == A_START) {                                                    \
                    if (!A_X_VALID()) { rejected[r]++; finished = 1; }                     \
                    else phase = A_LOOP;                                                   \
                }                                                                          \
                while (!finished && !blocked) {                                            \
                    int64_t count = counts[c], base = c * depth;                           \
                    if (phase == A_LOOP) {                                                 \
                        if (count > 0 && x_n[j] >= s_n[base]) {                            \
                            a_insert_##T(j, c, depth, G, d, x_geno, x_uid, x_n, x_sumf,    \
                                         x_sumbd, counts, s_geno, s_fit, s_desc, s_uid,    \
                                         s_n, s_sumf, s_sumbd);                            \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        int64_t h = table_find(h_mask, h_key, x_uid[j], x_n[j]);           \
                        if (h < 0) {                                                       \
                            /* x's next samples, and the members' for a challenge */       \
                            int64_t burst = x_burst[j];                                    \
                            for (int64_t k = 0; k < burst && nreq < req_cap; k++) {        \
                                if (k > 0 && table_find(h_mask, h_key, x_uid[j], x_n[j] + k) >= 0) continue;\
                                req_uid[nreq] = x_uid[j]; req_k[nreq] = x_n[j] + k;        \
                                req_src[nreq++] = j;                                       \
                            }                                                              \
                            x_burst[j] = 2 * burst < max_burst ? 2 * burst : max_burst;    \
                            if (speculate && count == depth) A_REQUEST_MEMBERS();          \
                            blocked = 1;                                                   \
                            break;                                                         \
                        }                                                                  \
                        x_n[j] += 1;                                                       \
                        x_sumf[j] += h_f[h];                                               \
                        for (int64_t e = 0; e < d; e++) xbd[e] += h_bd[h * d + e];         \
                        x_dead[j] |= !h_ok[h];                                             \
                        evals[r]++;                                                        \
                        if (!A_X_VALID()) { rejected[r]++; finished = 1; break; }          \
                        if (count == 0) {                                                  \
                            a_insert_##T(j, c, depth, G, d, x_geno, x_uid, x_n, x_sumf,    \
                                         x_sumbd, counts, s_geno, s_fit, s_desc, s_uid,    \
                                         s_n, s_sumf, s_sumbd);                            \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        if (count == depth && !(x_sumf[j] / x_n[j] >                       \
                                                s_sumf[base + count - 1] / s_n[base + count - 1]))\
                            phase = A_CHALLENGE;                                           \
                    } else { /* A_CHALLENGE: every member sampled once more */             \
                        int64_t missing = 0;                                               \
                        for (int64_t m = 0; m < count; m++)                                \
                            if (table_find(h_mask, h_key, s_uid[base + m], s_n[base + m]) < 0) missing = 1;\
                        if (missing) {                                                     \
                            A_REQUEST_MEMBERS();                                           \
                            blocked = 1;                                                   \
                            break;                                                         \
                        }                                                                  \
                        int64_t kept = 0;                                                  \
                        for (int64_t m = 0; m < count; m++) {                              \
                            int64_t s = base + m;                                          \
                            int64_t hm = table_find(h_mask, h_key, s_uid[s], s_n[s]);      \
                            s_n[s] += 1;                                                   \
                            s_sumf[s] += h_f[hm];                                          \
                            int ok = h_ok[hm];                                             \
                            for (int64_t e = 0; e < d; e++) {                              \
                                s_sumbd[s * d + e] += h_bd[hm * d + e];                    \
                                double mean = s_sumbd[s * d + e] / s_n[s];                 \
                                ok = ok && mean >= 0 && mean <= 1;                         \
                            }                                                              \
                            if (ok) w_order[kept++] = m;                                   \
                        }                                                                  \
                        evals[r] += count;                                                 \
                        a_resort_##T(c, depth, G, d, count, kept, w_order, s_geno, s_fit,  \
                                     s_desc, s_uid, s_n, s_sumf, s_sumbd, w_geno, w_uid,   \
                                     w_n, w_sumf, w_sumbd);                                \
                        counts[c] = kept;                                                  \
                        if (kept == 0) {                                                   \
                            a_insert_##T(j, c, depth, G, d, x_geno, x_uid, x_n, x_sumf,    \
                                         x_sumbd, counts, s_geno, s_fit, s_desc, s_uid,    \
                                         s_n, s_sumf, s_sumbd);                            \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        if (kept == depth && !(x_sumf[j] / x_n[j] >                        \
                                               s_sumf[base + kept - 1] / s_n[base + kept - 1])) {\
                            finished = 1; /* lost the challenge */                         \
                            break;                                                         \
                        }                                                                  \
                        phase = A_LOOP;                                                    \
                    }                                                                      \
                }                                                                          \
                x_phase[j] = finished ? A_DONE : phase;                                    \
                if (blocked) break;                                                        \
                lane_pos[lane] += 1;                                                       \
            }                                                                              \
        }                                                                                  \
        return nreq;                                                                       \
    }

/* x is valid: no invalid sample, mean descriptor inside [0, 1]^d (on the grid). */
#define A_X_VALID() a_valid(x_dead[j], xbd, x_n[j], d)
static inline int a_valid(uint8_t dead, const double *sumbd, int64_t n, int64_t d) {
    if (dead) return 0;
    for (int64_t e = 0; e < d; e++) {
        double mean = sumbd[e] / n;
        if (!(mean >= 0 && mean <= 1)) return 0;
    }
    return 1;
}

#define A_REQUEST_MEMBERS()                                                                \
    for (int64_t m = 0; m < count && nreq < req_cap; m++) {                                \
        int64_t s = base + m;                                                              \
        if (table_find(h_mask, h_key, s_uid[s], s_n[s]) >= 0) continue;                    \
        req_uid[nreq] = s_uid[s]; req_k[nreq] = s_n[s]; req_src[nreq++] = -(s + 1);        \
    }

/* Members kept after a challenge (w_order, in slot order) re-sorted by mean fitness,
 * stable, best first; the freed slots emptied; stored means refreshed. */
#define A_RESORT(T)                                                                        \
    static void a_resort_##T(int64_t c, int64_t depth, int64_t G, int64_t d, int64_t count,\
                             int64_t kept, int64_t *order, T *s_geno, T *s_fit, T *s_desc, \
                             int64_t *s_uid, int64_t *s_n, double *s_sumf, double *s_sumbd,\
                             T *w_geno, int64_t *w_uid, int64_t *w_n, double *w_sumf,      \
                             double *w_sumbd) {                                            \
        int64_t base = c * depth;                                                          \
        for (int64_t a = 1; a < kept; a++) { /* insertion sort: stable */                  \
            int64_t m = order[a], b = a;                                                   \
            double mean = s_sumf[base + m] / s_n[base + m];                                \
            while (b > 0 && mean > s_sumf[base + order[b - 1]] / s_n[base + order[b - 1]]) {\
                order[b] = order[b - 1];                                                   \
                b--;                                                                       \
            }                                                                              \
            order[b] = m;                                                                  \
        }                                                                                  \
        for (int64_t m = 0; m < count; m++) {                                              \
            int64_t s = base + m;                                                          \
            for (int64_t g = 0; g < G; g++) w_geno[m * G + g] = s_geno[s * G + g];         \
            w_uid[m] = s_uid[s]; w_n[m] = s_n[s]; w_sumf[m] = s_sumf[s];                   \
            for (int64_t e = 0; e < d; e++) w_sumbd[m * d + e] = s_sumbd[s * d + e];       \
        }                                                                                  \
        for (int64_t a = 0; a < count; a++) {                                              \
            int64_t s = base + a;                                                          \
            if (a < kept) {                                                                \
                int64_t m = order[a];                                                      \
                for (int64_t g = 0; g < G; g++) s_geno[s * G + g] = w_geno[m * G + g];     \
                s_uid[s] = w_uid[m]; s_n[s] = w_n[m]; s_sumf[s] = w_sumf[m];               \
                for (int64_t e = 0; e < d; e++) s_sumbd[s * d + e] = w_sumbd[m * d + e];   \
                s_fit[s] = (T)(s_sumf[s] / s_n[s]);                                        \
                for (int64_t e = 0; e < d; e++) s_desc[s * d + e] = (T)(s_sumbd[s * d + e] / s_n[s]);\
            } else {                                                                       \
                a_empty_##T(s, G, d, s_geno, s_fit, s_desc, s_uid, s_n, s_sumf, s_sumbd);  \
            }                                                                              \
        }                                                                                  \
    }

#define A_EMPTY(T)                                                                         \
    static void a_empty_##T(int64_t s, int64_t G, int64_t d, T *s_geno, T *s_fit,          \
                            T *s_desc, int64_t *s_uid, int64_t *s_n, double *s_sumf,       \
                            double *s_sumbd) {                                             \
        for (int64_t g = 0; g < G; g++) s_geno[s * G + g] = 0;                             \
        s_fit[s] = (T)NAN;                                                                 \
        for (int64_t e = 0; e < d; e++) { s_desc[s * d + e] = 0; s_sumbd[s * d + e] = 0; } \
        s_uid[s] = -1; s_n[s] = 0; s_sumf[s] = 0;                                          \
    }

/* x into cell c at its rank by mean fitness (after the members it is not strictly better
 * than); a full cell drops its last member, or x itself if x ranks last. */
#define A_INSERT(T)                                                                        \
    static void a_insert_##T(int64_t j, int64_t c, int64_t depth, int64_t G, int64_t d,    \
                             const T *x_geno, const int64_t *x_uid, const int64_t *x_n,    \
                             const double *x_sumf, const double *x_sumbd, int64_t *counts, \
                             T *s_geno, T *s_fit, T *s_desc, int64_t *s_uid, int64_t *s_n, \
                             double *s_sumf, double *s_sumbd) {                            \
        int64_t base = c * depth, count = counts[c], position = 0;                         \
        double mean = x_sumf[j] / x_n[j];                                                  \
        while (position < count && !(mean > s_sumf[base + position] / s_n[base + position]))\
            position++;                                                                    \
        if (position >= depth) return;                                                     \
        int64_t last = count < depth ? count : depth - 1;                                  \
        for (int64_t s = base + last; s > base + position; s--) {                          \
            for (int64_t g = 0; g < G; g++) s_geno[s * G + g] = s_geno[(s - 1) * G + g];   \
            s_fit[s] = s_fit[s - 1];                                                       \
            for (int64_t e = 0; e < d; e++) {                                              \
                s_desc[s * d + e] = s_desc[(s - 1) * d + e];                               \
                s_sumbd[s * d + e] = s_sumbd[(s - 1) * d + e];                             \
            }                                                                              \
            s_uid[s] = s_uid[s - 1]; s_n[s] = s_n[s - 1]; s_sumf[s] = s_sumf[s - 1];       \
        }                                                                                  \
        int64_t s = base + position;                                                       \
        for (int64_t g = 0; g < G; g++) s_geno[s * G + g] = x_geno[j * G + g];             \
        s_uid[s] = x_uid[j]; s_n[s] = x_n[j]; s_sumf[s] = x_sumf[j];                       \
        s_fit[s] = (T)(x_sumf[j] / x_n[j]);                                                \
        for (int64_t e = 0; e < d; e++) {                                                  \
            s_sumbd[s * d + e] = x_sumbd[j * d + e];                                       \
            s_desc[s * d + e] = (T)(x_sumbd[j * d + e] / x_n[j]);                          \
        }                                                                                  \
        counts[c] = count < depth ? count + 1 : depth;                                     \
    }

typedef float f32;
typedef double f64;
A_EMPTY(f32)
A_EMPTY(f64)
A_RESORT(f32)
A_RESORT(f64)
A_INSERT(f32)
A_INSERT(f64)
ADAPTIVE_ADVANCE(adaptive_advance_f32, f32)
ADAPTIVE_ADVANCE(adaptive_advance_f64, f64)

/* ------------------------------------------------- adaptive sampling with drifting elites
 * The sequential program itself (tests/qd_oracles.py, docs/variants.md), recursive re-adds
 * included, run one replication after another in arrival order. A sample missing from the
 * table is fetched through the caller's callback, together with the samples the program is
 * likely to ask for next (the individual's next ones, the members of its cell, the next
 * offspring's first ones), which the callback evaluates in one batch and adds to the
 * table. The table may be reallocated by the callback: its pointers are re-read from
 * table_state (key, fitness, descriptors, validity pointers and mask) after each call. */

typedef int64_t (*fetch_callback)(int64_t n);

/* Re-adds of drifted members nest (a re-add can challenge a cell whose drifted members are
 * re-added in turn); past this depth the run stops (failed = 2) rather than overflow the
 * C stack. */
#define MAX_NESTING 2000

#define DRIFT(T)                                                                           \
    typedef struct {                                                                       \
        int64_t depth, G, d, cells_per_rep, max_burst, first_burst, lookahead, member_extra;\
        int64_t catch_up, speculate;                                                       \
        const double *scale, *last; const int64_t *strides; int64_t round_binning;         \
        int64_t *counts; T *s_geno, *s_fit, *s_desc; int64_t *s_uid, *s_n;                 \
        double *s_sumf, *s_sumbd;                                                          \
        const int64_t *table_state;                                                        \
        int64_t req_cap, nreq; int64_t *req_uid, *req_k; T *req_geno;                      \
        int64_t *seen, seen_mask, *seen_slot; /* this fetch's requests, as a hash set */    \
        fetch_callback fetch;                                                              \
        int64_t *w_order; T *w_geno; int64_t *w_uid, *w_n; double *w_sumf, *w_sumbd;       \
        /* offspring of the replication being run, for look-ahead requests */             \
        const T *x_geno; const int64_t *x_uid, *x_n; const double *x_sumbd;                \
        const uint8_t *x_dead; const int64_t *queue;                                       \
        int64_t queue_next, queue_end;                                                     \
        int64_t rep, *evals, *rejected, failed, nesting;                                   \
    } drift_ctx_##T;                                                                       \
    typedef struct { T *geno; int64_t uid, n; double sumf; double *sumbd; uint8_t dead; }  \
        drift_ind_##T;                                                                     \
                                                                                           \
    static int64_t drift_cell_##T(drift_ctx_##T *x, const double *sumbd, int64_t n) {     \
        int64_t cell = 0;                                                                  \
        for (int64_t e = 0; e < x->d; e++) {                                               \
            double mean = sumbd[e] / n;                                                    \
            if (!(mean >= 0 && mean <= 1)) return -1;                                      \
            double scaled = mean * x->scale[e], coord;                                     \
            if (x->round_binning) coord = floor(scaled + 0.5);                             \
            else { coord = floor(scaled); if (x->last[e] < coord) coord = x->last[e]; }    \
            cell += (int64_t)coord * x->strides[e];                                        \
        }                                                                                  \
        return x->rep * x->cells_per_rep + cell;                                           \
    }                                                                                      \
                                                                                           \
    static void drift_request_##T(drift_ctx_##T *x, const T *geno, int64_t uid, int64_t k) {\
        if (x->nreq >= x->req_cap) return;                                                 \
        if (table_find(x->table_state[4], (const int64_t *)x->table_state[0], uid, k) >= 0) return;\
        int64_t key = (uid << SAMPLE_BITS) + k, h;                                         \
        for (h = (int64_t)(mix64((uint64_t)key) & (uint64_t)x->seen_mask); x->seen[h] != -1;\
             h = (h + 1) & x->seen_mask)                                                   \
            if (x->seen[h] == key) return; /* asked already in this fetch */               \
        x->seen[h] = key;                                                                  \
        x->seen_slot[x->nreq] = h;                                                         \
        x->req_uid[x->nreq] = uid; x->req_k[x->nreq] = k;                                  \
        for (int64_t g = 0; g < x->G; g++) x->req_geno[x->nreq * x->G + g] = geno[g];      \
        x->nreq++;                                                                         \
    }                                                                                      \
                                                                                           \
    /* A challenge of cell: each member's next sample, and a few more for a member that    \
     * drifts out and is re-added elsewhere. */                                            \
    static void drift_speculate_members_##T(drift_ctx_##T *x, int64_t cell) {              \
        for (int64_t m = 0; m < x->counts[cell]; m++) {                                    \
            int64_t s = cell * x->depth + m;                                               \
            for (int64_t k = 0; k < 1 + (x->speculate ? x->member_extra : 0); k++)         \
                drift_request_##T(x, x->s_geno + s * x->G, x->s_uid[s], x->s_n[s] + k);    \
        }                                                                                  \
    }                                                                                      \
                                                                                           \
    /* Requests for an individual aiming at cell: enough of its next samples to catch up   \
     * with the cell's best member (at least burst, at most max_burst), and the members'   \
     * next samples when the cell is full (a challenge may follow). */                     \
    static void drift_speculate_##T(drift_ctx_##T *x, const T *geno, int64_t uid, int64_t n,\
                                    int64_t cell, int64_t burst) {                         \
        int64_t want = burst;                                                              \
        if (x->catch_up && cell >= 0 && x->counts[cell] > 0 && x->s_n[cell * x->depth] - n > want)\
            want = x->s_n[cell * x->depth] - n;                                            \
        if (want > x->max_burst) want = x->max_burst;                                      \
        for (int64_t k = 0; k < want; k++) drift_request_##T(x, geno, uid, n + k);         \
        if (x->speculate && cell >= 0 && x->counts[cell] == x->depth)                      \
            drift_speculate_members_##T(x, cell);                                          \
    }                                                                                      \
                                                                                           \
    /* The next offspring, each with what its first cell suggests it will need. */        \
    static void drift_lookahead_##T(drift_ctx_##T *x) {                                    \
        for (int64_t q = x->queue_next; q < x->queue_end && q < x->queue_next + x->lookahead; q++) {\
            int64_t o = x->queue[q];                                                       \
            int64_t first = x->x_dead[o] ? -1 : drift_cell_##T(x, x->x_sumbd + o * x->d, x->x_n[o]);\
            if (first >= 0)                                                                \
                drift_speculate_##T(x, x->x_geno + o * x->G, x->x_uid[o], x->x_n[o], first, x->first_burst);\
        }                                                                                  \
    }                                                                                      \
                                                                                           \
    /* The table slot of (uid, k); on a miss, one fetch for it and the likely next ones.   \
     * -1 when the callback failed (the run stops). */                                     \
    static int64_t drift_sample_slot_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t cell,\
                                         int64_t burst) {                                  \
        int64_t h = table_find(x->table_state[4], (const int64_t *)x->table_state[0], y->uid, y->n);\
        if (h >= 0) return h;                                                              \
        x->nreq = 0;                                                                       \
        drift_speculate_##T(x, y->geno, y->uid, y->n, cell, burst);                        \
        drift_lookahead_##T(x);                                                            \
        for (int64_t r = 0; r < x->nreq; r++) x->seen[x->seen_slot[r]] = -1;               \
        if (x->fetch(x->nreq) != 0) { x->failed = 1; return -1; }                          \
        h = table_find(x->table_state[4], (const int64_t *)x->table_state[0], y->uid, y->n);\
        if (h < 0) x->failed = 1;                                                          \
        return h;                                                                          \
    }                                                                                      \
                                                                                           \
    /* The members' samples a challenge of cell needs (and the usual extras), fetched. */  \
    static int64_t drift_fetch_members_##T(drift_ctx_##T *x, int64_t cell) {               \
        x->nreq = 0;                                                                       \
        drift_speculate_members_##T(x, cell);                                              \
        drift_lookahead_##T(x);                                                            \
        for (int64_t r = 0; r < x->nreq; r++) x->seen[x->seen_slot[r]] = -1;               \
        if (x->fetch(x->nreq) != 0) { x->failed = 1; return -1; }                          \
        return 0;                                                                          \
    }                                                                                      \
                                                                                           \
    static void drift_take_##T(drift_ctx_##T *x, int64_t h, int64_t *n, double *sumf,      \
                               double *sumbd, uint8_t *dead) {                             \
        const double *h_f = (const double *)x->table_state[1];                             \
        const double *h_bd = (const double *)x->table_state[2];                            \
        const uint8_t *h_ok = (const uint8_t *)x->table_state[3];                          \
        *n += 1; *sumf += h_f[h];                                                          \
        for (int64_t e = 0; e < x->d; e++) sumbd[e] += h_bd[h * x->d + e];                 \
        *dead |= !h_ok[h];                                                                 \
        x->evals[x->rep]++;                                                                \
    }                                                                                      \
                                                                                           \
    static void drift_insert_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t c) {          \
        a_insert_##T(0, c, x->depth, x->G, x->d, y->geno, &y->uid, &y->n, &y->sumf,        \
                     y->sumbd, x->counts, x->s_geno, x->s_fit, x->s_desc, x->s_uid,        \
                     x->s_n, x->s_sumf, x->s_sumbd);                                       \
    }                                                                                      \
                                                                                           \
    static int drift_beaten_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t c) {           \
        int64_t count = x->counts[c], w = c * x->depth + count - 1;                        \
        return count == x->depth && !(y->sumf / y->n > x->s_sumf[w] / x->s_n[w]);           \
    }                                                                                      \
                                                                                           \
    static void drift_add_##T(drift_ctx_##T *x, drift_ind_##T *y);                         \
    static void drift_add_body_##T(drift_ctx_##T *x, drift_ind_##T *y);                    \
                                                                                           \
    /* Every member of cell c sampled once more: drop the invalid, take out the drifted    \
     * (re-added afterwards, in their order in the cell), sort the rest. */                \
    static void drift_challenge_##T(drift_ctx_##T *x, int64_t c) {                         \
        int64_t depth = x->depth, G = x->G, d = x->d, count = x->counts[c], base = c * depth;\
        for (int64_t m = 0; m < count; m++) { /* all missing samples in one fetch */        \
            int64_t s = base + m;                                                          \
            if (table_find(x->table_state[4], (const int64_t *)x->table_state[0], x->s_uid[s], x->s_n[s]) < 0) {\
                if (drift_fetch_members_##T(x, c) < 0) return;                             \
                break;                                                                     \
            }                                                                              \
        }                                                                                  \
        T moved_geno[depth * G]; double moved_sumbd[depth * d];                            \
        drift_ind_##T moved[depth];                                                        \
        int64_t kept = 0, n_moved = 0;                                                     \
        for (int64_t m = 0; m < count; m++) {                                              \
            int64_t s = base + m;                                                          \
            int64_t h = table_find(x->table_state[4], (const int64_t *)x->table_state[0], x->s_uid[s], x->s_n[s]);\
            if (h < 0) { x->failed = 1; return; }                                          \
            uint8_t dead = 0;                                                              \
            drift_take_##T(x, h, &x->s_n[s], &x->s_sumf[s], x->s_sumbd + s * d, &dead);    \
            int64_t cell = dead ? -1 : drift_cell_##T(x, x->s_sumbd + s * d, x->s_n[s]);   \
            if (cell < 0) continue; /* invalid: dropped */                                 \
            if (cell == c) { x->w_order[kept++] = m; continue; }                           \
            drift_ind_##T *v = &moved[n_moved];                                            \
            v->geno = moved_geno + n_moved * G; v->sumbd = moved_sumbd + n_moved * d;      \
            for (int64_t g = 0; g < G; g++) v->geno[g] = x->s_geno[s * G + g];             \
            for (int64_t e = 0; e < d; e++) v->sumbd[e] = x->s_sumbd[s * d + e];           \
            v->uid = x->s_uid[s]; v->n = x->s_n[s]; v->sumf = x->s_sumf[s]; v->dead = 0;   \
            n_moved++;                                                                     \
        }                                                                                  \
        a_resort_##T(c, depth, G, d, count, kept, x->w_order, x->s_geno, x->s_fit,         \
                     x->s_desc, x->s_uid, x->s_n, x->s_sumf, x->s_sumbd, x->w_geno,        \
                     x->w_uid, x->w_n, x->w_sumf, x->w_sumbd);                             \
        x->counts[c] = kept;                                                               \
        for (int64_t v = 0; v < n_moved && !x->failed; v++) drift_add_##T(x, &moved[v]);   \
    }                                                                                      \
                                                                                           \
    static void drift_add_##T(drift_ctx_##T *x, drift_ind_##T *y) {                        \
        if (x->nesting >= MAX_NESTING) { x->failed = 2; return; }                          \
        x->nesting++;                                                                      \
        drift_add_body_##T(x, y);                                                          \
        x->nesting--;                                                                      \
    }                                                                                      \
                                                                                           \
    static void drift_add_body_##T(drift_ctx_##T *x, drift_ind_##T *y) {                   \
        int64_t c = y->dead ? -1 : drift_cell_##T(x, y->sumbd, y->n);                      \
        if (c < 0) { x->rejected[x->rep]++; return; }                                      \
        int64_t cap = 8, used = 1, total = 0, burst = x->first_burst;                      \
        int64_t visit_cell_buf[8], visit_count_buf[8];                                     \
        int64_t *visit_cell = visit_cell_buf, *visit_count = visit_count_buf;              \
        visit_cell[0] = c; visit_count[0] = 1;                                             \
        int outcome = 0; /* 0: loop, 1: insert, 2: gone (rejected, lost, failed) */       \
        while (!outcome) {                                                                 \
            int64_t count = x->counts[c];                                                  \
            if (count > 0 && y->n >= x->s_n[c * x->depth]) break;                          \
            int64_t h = drift_sample_slot_##T(x, y, c, burst);                             \
            if (h < 0) { outcome = 2; break; }                                             \
            burst = 2 * burst < x->max_burst ? 2 * burst : x->max_burst;                   \
            drift_take_##T(x, h, &y->n, &y->sumf, y->sumbd, &y->dead);                     \
            c = y->dead ? -1 : drift_cell_##T(x, y->sumbd, y->n);                          \
            total++;                                                                       \
            if (c < 0) { x->rejected[x->rep]++; outcome = 2; break; }                      \
            int64_t v = 0;                                                                 \
            while (v < used && visit_cell[v] != c) v++;                                    \
            if (v == used) {                                                               \
                if (used == cap) { /* grow the visit list */                               \
                    int64_t *cells = malloc(2 * cap * sizeof(int64_t)), *counts = malloc(2 * cap * sizeof(int64_t));\
                    if (!cells || !counts) { free(cells); free(counts); x->failed = 1; outcome = 2; break; }\
                    memcpy(cells, visit_cell, cap * sizeof(int64_t));                      \
                    memcpy(counts, visit_count, cap * sizeof(int64_t));                    \
                    if (visit_cell != visit_cell_buf) { free(visit_cell); free(visit_count); }\
                    visit_cell = cells; visit_count = counts; cap *= 2;                    \
                }                                                                          \
                visit_cell[used] = c; visit_count[used++] = 0;                             \
            }                                                                              \
            visit_count[v]++;                                                              \
            if (x->counts[c] == 0) { outcome = 1; break; }                                 \
            if (drift_beaten_##T(x, y, c)) {                                               \
                drift_challenge_##T(x, c);                                                 \
                if (x->failed) { outcome = 2; break; }                                     \
                if (x->counts[c] == 0) { outcome = 1; break; }                             \
                if (drift_beaten_##T(x, y, c)) { outcome = 2; break; } /* lost */         \
            }                                                                              \
        }                                                                                  \
        if (!outcome) { /* left the loop level with the best member: the majority rule */  \
            int64_t v = 0;                                                                 \
            while (v < used && visit_cell[v] != c) v++;                                    \
            outcome = v < used && visit_count[v] > total / 2 ? 1 : 2;                      \
        }                                                                                  \
        if (visit_cell != visit_cell_buf) { free(visit_cell); free(visit_count); }         \
        if (outcome == 1) drift_insert_##T(x, y, c);                                       \
    }

DRIFT(f32)
DRIFT(f64)

#define DRIFT_RUN(NAME, T)                                                                 \
    int64_t NAME(int64_t n_lanes, int64_t depth, int64_t G, int64_t d, int64_t cells_per_rep,\
                 int64_t max_burst, int64_t first_burst, int64_t lookahead,                \
                 int64_t member_extra, int64_t catch_up, int64_t speculate, const double *scale, const double *last, const int64_t *strides,          \
                 int64_t round_binning,                                                    \
                 const int64_t *lane_start, const int64_t *lane_end, const int64_t *queue,  \
                 const int64_t *lane_rep,                                                  \
                 const T *x_geno, const int64_t *x_uid, const int64_t *x_n,                \
                 const double *x_sumf, const double *x_sumbd, const uint8_t *x_dead,       \
                 int64_t *evals, int64_t *rejected,                                        \
                 int64_t *counts, T *s_geno, T *s_fit, T *s_desc, int64_t *s_uid,          \
                 int64_t *s_n, double *s_sumf, double *s_sumbd,                            \
                 const int64_t *table_state, int64_t req_cap, int64_t *req_uid,            \
                 int64_t *req_k, T *req_geno, int64_t *seen, int64_t seen_mask,            \
                 int64_t *seen_slot, fetch_callback fetch,                                 \
                 int64_t *w_order, T *w_geno, int64_t *w_uid, int64_t *w_n,                \
                 double *w_sumf, double *w_sumbd) {                                        \
        drift_ctx_##T x = {depth, G, d, cells_per_rep, max_burst, first_burst, lookahead,  \
                           member_extra, catch_up, speculate,                              \
                           scale, last, strides, round_binning, counts, s_geno, s_fit,     \
                           s_desc, s_uid, s_n, s_sumf, s_sumbd, table_state, req_cap, 0,   \
                           req_uid, req_k, req_geno, seen, seen_mask, seen_slot, fetch,    \
                           w_order, w_geno, w_uid, w_n,                                    \
                           w_sumf, w_sumbd, x_geno, x_uid, x_n, x_sumbd, x_dead, queue, 0, \
                           0, 0, evals,                                                    \
                           rejected, 0, 0};                                                \
        double sumbd[d];                                                                   \
        for (int64_t lane = 0; lane < n_lanes && !x.failed; lane++) {                      \
            x.rep = lane_rep[lane];                                                        \
            x.queue_end = lane_end[lane];                                                  \
            for (int64_t q = lane_start[lane]; q < lane_end[lane] && !x.failed; q++) {     \
                int64_t j = queue[q];                                                      \
                x.queue_next = q + 1;                                                      \
                for (int64_t e = 0; e < d; e++) sumbd[e] = x_sumbd[j * d + e];             \
                drift_ind_##T y = {(T *)(x_geno + j * G), x_uid[j], x_n[j], x_sumf[j], sumbd, x_dead[j]};\
                drift_add_##T(&x, &y);                                                     \
            }                                                                              \
        }                                                                                  \
        return x.failed;                                                                   \
    }

DRIFT_RUN(adaptive_drift_run_f32, f32)
DRIFT_RUN(adaptive_drift_run_f64, f64)

DEEP_GRID_INSERT(deep_grid_insert_f32, float)
DEEP_GRID_INSERT(deep_grid_insert_f64, double)
MAP_ELITES_INSERT(map_elites_insert_f32, float)
MAP_ELITES_INSERT(map_elites_insert_f64, double)
ROULETTE(roulette_f32, float, nextafterf)
ROULETTE(roulette_f64, double, nextafter)
CARTESIAN_INDEX(cartesian_index_f32, float, floorf)
CARTESIAN_INDEX(cartesian_index_f64, double, floor)

/* A version number the loader checks, so a stale cached build is never used. */
int dgtorch_kernels_version(void) { return 8; }
