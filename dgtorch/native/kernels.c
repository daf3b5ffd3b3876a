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
                 const int64_t *lane_start, const int64_t *lane_end, int64_t *lane_pos,    \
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
                            if (count == depth) A_REQUEST_MEMBERS();                       \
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

DEEP_GRID_INSERT(deep_grid_insert_f32, float)
DEEP_GRID_INSERT(deep_grid_insert_f64, double)
MAP_ELITES_INSERT(map_elites_insert_f32, float)
MAP_ELITES_INSERT(map_elites_insert_f64, double)
ROULETTE(roulette_f32, float, nextafterf)
ROULETTE(roulette_f64, double, nextafter)
CARTESIAN_INDEX(cartesian_index_f32, float, floorf)
CARTESIAN_INDEX(cartesian_index_f64, double, floor)

/* A version number the loader checks, so a stale cached build is never used. */
int dgtorch_kernels_version(void) { return 6; }
