/* Shared by adaptive.c and drift.c: the sample table and the cell edits of adaptive
 * sampling (insert by rank, re-sort after a challenge, empty a slot).
 *
 * Storage is the AdaptiveGrid's, flat over slots: members sorted by mean fitness, best
 * first; empty slots hold genotype 0, uid -1, 0 samples, zero sums, NaN fitness and zero
 * descriptors. Sums are in double and the stored means are (T)(sum / n), as in torch.
 * Samples are keyed by (uid, sample number) in an open-addressing table the caller fills.
 *
 * No grid arithmetic here: the caller's fetch stores with each sample the cell of the
 * individual's running mean after it (its grid's own index), so one program serves every
 * grid (native/adaptive.py).
 */
#ifndef DGTORCH_ADAPTIVE_H
#define DGTORCH_ADAPTIVE_H

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "hash.h"

/* Constants shared with Python, defined once there and passed by the loader
 * (dgtorch/native/loader.py, DEFINES). */
#ifndef DGTORCH_SAMPLE_BITS
#error "DGTORCH_SAMPLE_BITS undefined: build through dgtorch/native/loader.py (dgtorch.keys.SAMPLE_BITS)"
#endif
#ifndef DGTORCH_TABLE_BLOCK
#error "DGTORCH_TABLE_BLOCK undefined: build through dgtorch/native/loader.py (loader.TABLE_BLOCK)"
#endif
#define SAMPLE_BITS DGTORCH_SAMPLE_BITS
#define TABLE_BLOCK DGTORCH_TABLE_BLOCK
enum { A_START = 0, A_LOOP = 1, A_CHALLENGE = 2, A_DONE = 3 };

/* The sample table: open addressing over blocks of TABLE_BLOCK slots. Sample k of an
 * individual lives at offset k % TABLE_BLOCK of a block found by hashing (uid, k /
 * TABLE_BLOCK) and probing block after block, so the consecutive samples the protocol
 * takes of one individual share cache lines (each offset is its own open-addressing table
 * over the blocks; the caller keeps every offset's load under 1/2). Keys are -1 where free.
 *
 * A slot holds the sample's fitness, the individual's descriptor sums after it (the sums
 * before it, as the kernel handed them over with the request, plus the sample, added in
 * double as the kernel adds) and its code: the cell of the mean descriptor sums / (k + 1)
 * by the container's grid, GRID_OFF (-1) off the grid, or A_DEAD when the sample itself
 * is invalid. An individual's samples in one call are taken in order from one exact state
 * (sums before a sample are a fixed function of the ones before it), so a slot's sums and
 * cell always apply to the individual that takes it. */
#define A_DEAD (-2)

static inline int64_t table_first_slot(int64_t mask, int64_t uid, int64_t k) {
    uint64_t block = mix64(((uint64_t)uid << SAMPLE_BITS) + (uint64_t)k / TABLE_BLOCK);
    return (int64_t)((block * TABLE_BLOCK + (uint64_t)k % TABLE_BLOCK) & (uint64_t)mask);
}

static inline int64_t table_next_slot(int64_t mask, int64_t h) { return (h + TABLE_BLOCK) & mask; }

/* Start loading the first slot of (uid, k) of the table in table_state (key, fitness,
 * descriptor sums and code pointers, then the mask), for a lookup soon after. */
static inline void table_prefetch(const int64_t *table_state, int64_t d, int64_t uid, int64_t k) {
    int64_t h = table_first_slot(table_state[4], uid, k);
    __builtin_prefetch((const int64_t *)table_state[0] + h);
    __builtin_prefetch((const double *)table_state[1] + h);
    __builtin_prefetch((const double *)table_state[2] + h * d);
    __builtin_prefetch((const int32_t *)table_state[3] + h);
}

static inline int64_t table_key(int64_t uid, int64_t k) { return (uid << SAMPLE_BITS) + k; }

/* Slot of (uid, k), or -1. */
static inline int64_t table_find(int64_t mask, const int64_t *h_key, int64_t uid, int64_t k) {
    int64_t key = table_key(uid, k);
    for (int64_t h = table_first_slot(mask, uid, k);; h = table_next_slot(mask, h)) {
        if (h_key[h] == key) return h;
        if (h_key[h] == -1) return -1;
    }
}

/* Slot of (uid, k), or -1, given the slot of (uid, k - 1) (-1 if unknown): usually the
 * next slot of the same block, which spares the hash and the probe. */
static inline int64_t table_find_after(int64_t mask, const int64_t *h_key, int64_t uid, int64_t k,
                                       int64_t previous) {
    if (previous >= 0 && k % TABLE_BLOCK != 0 && h_key[previous + 1] == table_key(uid, k)) return previous + 1;
    return table_find(mask, h_key, uid, k);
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

#endif
