/* The Cartesian grid's cell of one descriptor, for containers.c (CartesianGrid.index): per axis x * scale, then floor(. + 0.5)
 * ("round" binning) or min(floor(.), last) ("floor" binning), in T as torch computes it;
 * the cell is the sum of coordinate * stride, or -1 when an entry lies outside [0, 1] or
 * is NaN. Build with -ffp-contract=off. */
#ifndef DGTORCH_GRID_H
#define DGTORCH_GRID_H

#include <math.h>
#include <stdint.h>

#define CARTESIAN_CELL(T, FLOOR)                                                           \
    /* The coordinate on one axis of an entry v in [0, 1]. */                              \
    static inline int64_t cartesian_coordinate_##T(T v, T scale, T last,                   \
                                                   int64_t round_binning) {                \
        T scaled = v * scale, coord;                                                       \
        if (round_binning) {                                                               \
            coord = FLOOR(scaled + (T)0.5);                                                \
        } else {                                                                           \
            coord = FLOOR(scaled);                                                         \
            if (last < coord) coord = last;                                                \
        }                                                                                  \
        return (int64_t)coord;                                                             \
    }                                                                                      \
                                                                                           \
    static inline int64_t cartesian_cell_##T(const T *x, int64_t dim, const T *scale,      \
                                             const T *last, const int64_t *strides,        \
                                             int64_t round_binning) {                      \
        int64_t cell = 0;                                                                  \
        for (int64_t k = 0; k < dim; k++) {                                                \
            if (!(x[k] >= 0 && x[k] <= 1)) return -1;                                      \
            cell += cartesian_coordinate_##T(x[k], scale[k], last[k], round_binning) * strides[k];\
        }                                                                                  \
        return cell;                                                                       \
    }

CARTESIAN_CELL(float, floorf)
CARTESIAN_CELL(double, floor)

#endif
