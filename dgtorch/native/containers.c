/* dgtorch's native CPU kernels for the containers: the Deep-Grid and MAP-Elites inserts,
 * Deep-Grid's in-cell roulette, the uniform draw of filled cells and the Cartesian grid's
 * cell index.
 *
 * Each kernel is the sequential rule itself, one row after another, on the containers'
 * own storage. The torch code in dgtorch/containers and dgtorch/selection computes the
 * same result with batched tensor ops; these loops exist because on a CPU the batched
 * form costs ~20 tensor ops of ~10 us each per call, where the loop over a few thousand
 * rows costs tens of microseconds. Given the same inputs (random numbers included) both
 * give bit-identical results, which tests/test_native.py checks.
 *
 * Conventions (set by dgtorch/native/containers.py, which checks them before each call):
 * contiguous arrays; cells are flat ids, -1 for a descriptor outside the grid; counts
 * are int64; the bool outputs are uint8.
 * Build with -ffp-contract=off: the float operations must round as torch's do.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "grid.h"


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

/* The uniform draw of filled cells (dgtorch.containers.filled.draw_filled): row i of
 * replication r takes k = (int64)(u[r * n + i] * filled[r]) (truncation == floor, u >= 0),
 * at most num_cells - 1, and cells[r * n + i] = r * num_cells + rows[r * num_cells + k];
 * valid[r * n + i]: replication r holds a filled cell. A negative k (a negative count, which
 * torch's gather refuses) returns its row + 1 before any write; 0 means done. */
int64_t draw_filled(int64_t replications, int64_t num_cells, int64_t n, const int64_t *rows,
                    const int64_t *filled, const double *u, int64_t *cells, uint8_t *valid) {
    for (int64_t r = 0; r < replications; r++)
        for (int64_t i = 0; i < n; i++)
            if ((int64_t)(u[r * n + i] * (double)filled[r]) < 0) return r * n + i + 1;
    for (int64_t r = 0; r < replications; r++) {
        double count = (double)filled[r];
        for (int64_t i = 0; i < n; i++) {
            int64_t k = (int64_t)(u[r * n + i] * count);
            if (k > num_cells - 1) k = num_cells - 1;
            cells[r * n + i] = r * num_cells + rows[r * num_cells + k];
            valid[r * n + i] = filled[r] > 0;
        }
    }
    return 0;
}

/* CartesianGrid.index, row by row (grid.h). */
#define CARTESIAN_INDEX(NAME, T)                                                           \
    void NAME(int64_t n, int64_t dim, const T *descriptors, const T *scale, const T *last, \
              const int64_t *strides, int64_t round_binning, int64_t *cells) {             \
        for (int64_t i = 0; i < n; i++)                                                    \
            cells[i] = cartesian_cell_##T(descriptors + i * dim, dim, scale, last, strides,\
                                          round_binning);                                  \
    }

DEEP_GRID_INSERT(deep_grid_insert_f32, float)
DEEP_GRID_INSERT(deep_grid_insert_f64, double)
MAP_ELITES_INSERT(map_elites_insert_f32, float)
MAP_ELITES_INSERT(map_elites_insert_f64, double)
ROULETTE(roulette_f32, float, nextafterf)
ROULETTE(roulette_f64, double, nextafter)

/* Rows the roulette advances together: its caller sizes the work array from it. */
int64_t roulette_lanes(void) { return LANES; }
CARTESIAN_INDEX(cartesian_index_f32, float)
CARTESIAN_INDEX(cartesian_index_f64, double)
