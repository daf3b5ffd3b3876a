/* Adaptive sampling without drift (docs/variants.md; tests/qd_oracles.py holds the rule as
 * a sequential program), for any grid. An offspring only ever touches the cell of
 * its first descriptor, so the offspring of one cell form a lane, run in arrival order,
 * and lanes are independent. A lane that needs a sample it does not find in the table
 * stops, and records it (with the next ones it will likely need) as a request. The caller
 * evaluates the requests, adds them to the table and calls again, until no lane is left
 * waiting. Every sample the sequential protocol takes is counted once, whichever call
 * computed it. Build with -ffp-contract=off.
 */

#include "adaptive.h"

/* Rows (uid, k) into the sample table (adaptive.h): fitness as double, the descriptor
 * sums after the sample and its code (cell[i], or A_DEAD when ok[i] is 0 or, given bd, a
 * value of the sample is not finite). offset_load counts the samples at each offset of a
 * block (the caller's growth rule). Every cell id is checked first: returns 0, i + 1 when
 * cell[i] is neither -1 nor in [0, num_cells) (nothing written), or -1 when an offset has
 * no free slot left (the growth rule was broken; rows before that one are in). */
#define SAMPLE_TABLE_INSERT(NAME, T)                                                       \
    int64_t NAME(int64_t n, int64_t d, int64_t mask, int64_t num_cells, const int64_t *uid,\
                 const int64_t *k, const T *f, const T *bd, const uint8_t *ok,             \
                 const double *sums, const int64_t *cell, int64_t *h_key, double *h_f,     \
                 double *h_sums, int32_t *h_code, int64_t *offset_load) {                  \
        for (int64_t i = 0; i < n; i++)                                                    \
            if (cell[i] < -1 || cell[i] >= num_cells) return i + 1;                        \
        int64_t blocks = (mask + 1) / TABLE_BLOCK;                                         \
        for (int64_t i = 0; i < n; i++) {                                                  \
            int64_t key = table_key(uid[i], k[i]);                                         \
            int64_t h = table_first_slot(mask, uid[i], k[i]), probes = 0;                  \
            while (h_key[h] != -1 && h_key[h] != key) {                                    \
                if (++probes == blocks) return -1;                                         \
                h = table_next_slot(mask, h);                                              \
            }                                                                              \
            int valid = ok[i] && isfinite(f[i]);                                           \
            for (int64_t e = 0; bd && e < d; e++) valid &= isfinite(bd[i * d + e]);        \
            h_key[h] = key;                                                                \
            h_f[h] = (double)f[i];                                                         \
            for (int64_t e = 0; e < d; e++) h_sums[h * d + e] = sums[i * d + e];           \
            h_code[h] = valid ? (int32_t)cell[i] : A_DEAD;                                 \
            offset_load[k[i] % TABLE_BLOCK]++;                                             \
        }                                                                                  \
        return 0;                                                                          \
    }

SAMPLE_TABLE_INSERT(sample_table_insert_f32, float)
SAMPLE_TABLE_INSERT(sample_table_insert_f64, double)

/* The running descriptor sums a fetch's samples lead to, in the kernels' order: row i
 * (sample k[i] of its individual) adds its descriptor bd[i] (as double) to the sums
 * before it, which are base[i] when pred[i] is -1, else the sums row pred[i] (< i, the
 * individual's previous sample, in the same fetch) leads to; means[i] = sums[i] / (k[i]
 * + 1), the mean descriptor whose cell the caller looks up. Returns 0, or i + 1 when
 * pred[i] does not point to an earlier row (nothing after row i written). */
#define RUNNING_SUMS(NAME, T)                                                              \
    int64_t NAME(int64_t n, int64_t d, const int64_t *k, const int64_t *pred,              \
                 const double *base, const T *bd, double *sums, double *means) {           \
        for (int64_t i = 0; i < n; i++) {                                                  \
            if (pred[i] >= i || pred[i] < -1) return i + 1;                                \
            const double *before = pred[i] < 0 ? base + i * d : sums + pred[i] * d;        \
            double count = (double)(k[i] + 1);                                             \
            for (int64_t e = 0; e < d; e++) {                                              \
                sums[i * d + e] = before[e] + (double)bd[i * d + e];                       \
                means[i * d + e] = sums[i * d + e] / count;                                \
            }                                                                              \
        }                                                                                  \
        return 0;                                                                          \
    }

RUNNING_SUMS(running_sums_f32, float)
RUNNING_SUMS(running_sums_f64, double)


#define ADAPTIVE_ADVANCE(NAME, T)                                                          \
    int64_t NAME(int64_t n_lanes, int64_t depth, int64_t G, int64_t d, int64_t max_burst,  \
                 int64_t speculate, const int64_t *lane_start, const int64_t *lane_end,    \
                 int64_t *lane_pos, const int64_t *queue,                                  \
                 const T *x_geno, const int64_t *x_uid, int64_t *x_n, double *x_sumf,      \
                 double *x_sumbd, uint8_t *x_dead, const int64_t *x_cell,                  \
                 const int64_t *x_rep, int64_t *x_burst, int64_t *x_phase,                 \
                 int64_t *evals, int64_t *rejected,                                        \
                 int64_t *counts, T *s_geno, T *s_fit, T *s_desc, int64_t *s_uid,          \
                 int64_t *s_n, double *s_sumf, double *s_sumbd,                            \
                 int64_t h_mask, const int64_t *h_key, const double *h_f,                  \
                 const double *h_sums, const int32_t *h_code,                              \
                 int64_t req_cap, int64_t *req_uid, int64_t *req_k, int64_t *req_src,      \
                 int64_t *req_pred, double *req_base,                                      \
                 int64_t *w_order, T *w_geno, int64_t *w_uid, int64_t *w_n,                \
                 double *w_sumf, double *w_sumbd) {                                        \
        int64_t nreq = 0;                                                                  \
        /* a request: sample k of uid, whose genotype is offspring src or slot -(src+1),   \
         * after the descriptor sums req_base (pred -1) or those request pred leads to */  \
        for (int64_t lane = 0; lane < n_lanes; lane++) {                                   \
            while (lane_pos[lane] < lane_end[lane]) {                                      \
                int64_t j = queue[lane_pos[lane]], c = x_cell[j], r = x_rep[j];            \
                double *xbd = x_sumbd + j * d;                                             \
                int64_t phase = x_phase[j];                                                \
                int finished = 0, blocked = 0;                                             \
                if (phase == A_START) { /* the first sample's cell: -1 when off the grid */\
                    if (x_dead[j] || c < 0) { rejected[r]++; finished = 1; }               \
                    else phase = A_LOOP;                                                   \
                }                                                                          \
                while (!finished && !blocked) {                                            \
                    int64_t count = counts[c], base = c * depth;                           \
                    if (phase == A_LOOP) {                                                 \
                        if (count > 0 && x_n[j] >= s_n[base]) {                            \
                            A_INSERT_X(T);                                                 \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        int64_t h = table_find(h_mask, h_key, x_uid[j], x_n[j]);           \
                        if (h < 0) {                                                       \
                            /* x's next samples, and the members' for a challenge */       \
                            int64_t burst = x_burst[j], pred = -1;                         \
                            const double *before = xbd;                                    \
                            for (int64_t k = 0; k < burst && nreq < req_cap; k++) {        \
                                int64_t hk = k > 0 ? table_find(h_mask, h_key, x_uid[j], x_n[j] + k) : -1;\
                                if (hk >= 0) { before = h_sums + hk * d; pred = -1; continue; }\
                                A_REQUEST(x_uid[j], x_n[j] + k, j, pred, before);          \
                                pred = nreq - 1;                                           \
                            }                                                              \
                            x_burst[j] = 2 * burst < max_burst ? 2 * burst : max_burst;    \
                            if (speculate && count == depth) A_REQUEST_MEMBERS();          \
                            blocked = 1;                                                   \
                            break;                                                         \
                        }                                                                  \
                        x_n[j] += 1;                                                       \
                        x_sumf[j] += h_f[h];                                               \
                        for (int64_t e = 0; e < d; e++) xbd[e] = h_sums[h * d + e];        \
                        x_dead[j] |= h_code[h] == A_DEAD;                                  \
                        evals[r]++;                                                        \
                        /* valid: no invalid sample, the mean on the grid */               \
                        if (x_dead[j] || h_code[h] < 0) { rejected[r]++; finished = 1; break; }\
                        if (count == 0) {                                                  \
                            A_INSERT_X(T);                                                 \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        if (A_BEATEN(count)) phase = A_CHALLENGE;                          \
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
                            for (int64_t e = 0; e < d; e++) s_sumbd[s * d + e] = h_sums[hm * d + e];\
                            if (h_code[hm] >= 0) w_order[kept++] = m; /* else dropped */   \
                        }                                                                  \
                        evals[r] += count;                                                 \
                        a_resort_##T(c, depth, G, d, count, kept, w_order, s_geno, s_fit,  \
                                     s_desc, s_uid, s_n, s_sumf, s_sumbd, w_geno, w_uid,   \
                                     w_n, w_sumf, w_sumbd);                                \
                        counts[c] = kept;                                                  \
                        if (kept == 0) {                                                   \
                            A_INSERT_X(T);                                                 \
                            finished = 1;                                                  \
                            break;                                                         \
                        }                                                                  \
                        if (A_BEATEN(kept)) { finished = 1; break; } /* lost */            \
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

/* x into its cell by rank; x no better than the worst of a full cell of count members. */
#define A_INSERT_X(T)                                                                      \
    a_insert_##T(j, c, depth, G, d, x_geno, x_uid, x_n, x_sumf, x_sumbd, counts, s_geno,   \
                 s_fit, s_desc, s_uid, s_n, s_sumf, s_sumbd)
#define A_BEATEN(count)                                                                    \
    ((count) == depth && !(x_sumf[j] / x_n[j] > s_sumf[base + (count) - 1] / s_n[base + (count) - 1]))

/* One request row: sample k of uid (genotype source src), after the sums `before` (pred
 * -1) or those of request row pred. */
#define A_REQUEST(uid, k, src, pred, before)                                               \
    do {                                                                                   \
        req_uid[nreq] = (uid); req_k[nreq] = (k); req_src[nreq] = (src);                   \
        req_pred[nreq] = (pred);                                                           \
        if ((pred) < 0)                                                                    \
            for (int64_t e = 0; e < d; e++) req_base[nreq * d + e] = (before)[e];          \
        nreq++;                                                                            \
    } while (0)

#define A_REQUEST_MEMBERS()                                                                \
    for (int64_t m = 0; m < count && nreq < req_cap; m++) {                                \
        int64_t s = base + m;                                                              \
        if (table_find(h_mask, h_key, s_uid[s], s_n[s]) >= 0) continue;                    \
        A_REQUEST(s_uid[s], s_n[s], -(s + 1), -1, s_sumbd + s * d);                        \
    }

ADAPTIVE_ADVANCE(adaptive_advance_f32, f32)
ADAPTIVE_ADVANCE(adaptive_advance_f64, f64)
