/* One Gauss-Newton iteration's sums of robotd's scan matcher, compiled.
 *
 * services/mapping/matcher.py matches a scan to the map with Hector's cost,
 * sum_i (1 - M(S_i(xi)))^2, M the bilinear interpolation of the matching map. Each
 * iteration rotates the beams, looks up M and its gradient under every beam, and sums the
 * 3 x 3 Hessian J^T J and the gradient J^T r. In numpy that is about 25 array operations of
 * 1-3 us call overhead each for a few hundred beams: most of a match's time. This file does
 * the same arithmetic in one pass (matcher.py's _sums_numpy is the reference, and the
 * fallback when no C compiler was at hand at install: tests/test_matcher_kernel.py holds
 * the two together). The Levenberg-Marquardt logic stays in Python.
 *
 * The GIL is kept: a call is a few microseconds (682 beams), less than handing the GIL to
 * another thread and waiting for it back would cost; the event loop still gets it at the
 * interpreter's switch interval, as it did while numpy matched.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

/* IEEE 754 half to double (finished submaps keep their pyramid in float16). */
static double half_to_double(uint16_t h) {
    int sign = (h >> 15) & 1;
    int exponent = (h >> 10) & 0x1f;
    int mantissa = h & 0x3ff;
    double value;
    if (exponent == 0) {
        value = ldexp((double)mantissa, -24); /* subnormal */
    } else if (exponent == 31) {
        value = mantissa ? NAN : INFINITY;
    } else {
        value = ldexp((double)(mantissa | 0x400), exponent - 25);
    }
    return sign ? -value : value;
}

typedef enum { FIELD_F16, FIELD_F32, FIELD_F64 } field_kind;

/* A buffer's struct format without its byte-order mark ("<f" is "f"; none is "B"). */
static const char *bare_format(const Py_buffer *view) {
    const char *format = view->format ? view->format : "B";
    return (*format == '<' || *format == '=' || *format == '@') ? format + 1 : format;
}

static inline double cell_at(const void *data, field_kind kind, Py_ssize_t index) {
    switch (kind) {
    case FIELD_F16:
        return half_to_double(((const uint16_t *)data)[index]);
    case FIELD_F32:
        return (double)((const float *)data)[index];
    default:
        return ((const double *)data)[index];
    }
}

static const char sums_doc[] =
    "sums(field, beams, cos, sin, shift_u, shift_v, scale) -> (cost, mean, h, g)\n\n"
    "field: 2-D C-contiguous float16/32/64 map (row, column), cell centres at integers.\n"
    "beams: (N, 2) C-contiguous float64, the scan in cells (base frame).\n"
    "Each beam is rotated by (cos, sin), shifted by (shift_u, shift_v) cells and clamped to\n"
    "the grid. cost: sum (1 - M)^2; mean: mean M; h: the six upper entries of J^T J\n"
    "(h00, h01, h02, h11, h12, h22); g: J^T r, with J's rows d/dx and d/dy (scale: cells\n"
    "per metre) and d/dtheta.";

/* Catmull-Rom weights of the four taps at -1, 0, 1, 2 for fraction t, and their
 * derivatives in t (matcher.py's _catmull_rom, written out). */
static inline void catmull_rom(double t, double w[4], double d[4]) {
    const double t2 = t * t, t3 = t2 * t;
    w[0] = 0.5 * (-t + 2.0 * t2 - t3);
    w[1] = 0.5 * (2.0 - 5.0 * t2 + 3.0 * t3);
    w[2] = 0.5 * (t + 4.0 * t2 - 3.0 * t3);
    w[3] = 0.5 * (-t2 + t3);
    d[0] = 0.5 * (-1.0 + 4.0 * t - 3.0 * t2);
    d[1] = 0.5 * (-10.0 * t + 9.0 * t2);
    d[2] = 0.5 * (1.0 + 8.0 * t - 9.0 * t2);
    d[3] = 0.5 * (-2.0 * t + 3.0 * t2);
}

static PyObject *accumulate(PyObject *args, int cubic) {
    PyObject *field_obj, *beams_obj;
    double c, s, shift_u, shift_v, scale;
    if (!PyArg_ParseTuple(args, "OOddddd", &field_obj, &beams_obj, &c, &s, &shift_u, &shift_v,
                          &scale))
        return NULL;
    Py_buffer field, beams;
    if (PyObject_GetBuffer(field_obj, &field, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(beams_obj, &beams, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&field);
        return NULL;
    }
    PyObject *result = NULL;
    field_kind kind;
    const char *format = bare_format(&field);
    if (strcmp(format, "e") == 0 && field.itemsize == 2)
        kind = FIELD_F16;
    else if (strcmp(format, "f") == 0 && field.itemsize == 4)
        kind = FIELD_F32;
    else if (strcmp(format, "d") == 0 && field.itemsize == 8)
        kind = FIELD_F64;
    else {
        PyErr_Format(PyExc_TypeError, "field: expected float16, float32 or float64, got '%s'",
                     format);
        goto done;
    }
    if (field.ndim != 2 || field.shape[0] < 2 + 2 * cubic || field.shape[1] < 2 + 2 * cubic) {
        PyErr_SetString(PyExc_ValueError, cubic ? "field: expected a 2-D grid of at least 4 x 4"
                                                : "field: expected a 2-D grid of at least 2 x 2");
        goto done;
    }
    if (strcmp(bare_format(&beams), "d") != 0 || beams.ndim != 2 || beams.shape[1] != 2) {
        PyErr_SetString(PyExc_ValueError, "beams: expected (N, 2) float64");
        goto done;
    }
    {
        const Py_ssize_t rows = field.shape[0], cols = field.shape[1];
        const Py_ssize_t n = beams.shape[0];
        const double *b = (const double *)beams.buf;
        const void *data = field.buf;
        /* The coordinates a lookup may start from: bilinear, from the first cell to just
         * inside the last; bicubic, one cell in from each edge (its 4 x 4 taps). */
        const double first = cubic ? 1.0 : 0.0;
        const double last_u = (double)cols - (cubic ? 2.000001 : 1.000001);
        const double last_v = (double)rows - (cubic ? 2.000001 : 1.000001);
        double cost = 0.0, total = 0.0;
        double h00 = 0.0, h01 = 0.0, h02 = 0.0, h11 = 0.0, h12 = 0.0, h22 = 0.0;
        double g0 = 0.0, g1 = 0.0, g2 = 0.0;
        for (Py_ssize_t i = 0; i < n; i++) {
            const double bu = b[2 * i], bv = b[2 * i + 1];
            const double qu = bu * c - bv * s, qv = bu * s + bv * c; /* rotated, cells */
            double u = qu + shift_u, v = qv + shift_v;
            /* Beyond the edge reads the edge (fmax/fmin also turn a NaN into the edge). */
            u = fmin(fmax(u, first), last_u);
            v = fmin(fmax(v, first), last_v);
            const Py_ssize_t cu = (Py_ssize_t)u, cv = (Py_ssize_t)v;
            const double fu = u - (double)cu, fv = v - (double)cv;
            double m, du, dv;
            if (cubic) {
                double wu[4], wdu[4], wv[4], wdv[4];
                catmull_rom(fu, wu, wdu);
                catmull_rom(fv, wv, wdv);
                const Py_ssize_t base = (cv - 1) * cols + (cu - 1);
                m = du = dv = 0.0;
                for (int row = 0; row < 4; row++) {
                    double along = 0.0, along_du = 0.0;
                    for (int col = 0; col < 4; col++) {
                        const double cell = cell_at(data, kind, base + row * cols + col);
                        along += cell * wu[col];
                        along_du += cell * wdu[col];
                    }
                    m += wv[row] * along;
                    du += wv[row] * along_du;
                    dv += wdv[row] * along;
                }
            } else {
                const Py_ssize_t at = cv * cols + cu;
                const double m00 = cell_at(data, kind, at), m01 = cell_at(data, kind, at + 1);
                const double m10 = cell_at(data, kind, at + cols);
                const double m11 = cell_at(data, kind, at + cols + 1);
                const double d_top = m01 - m00, d_bottom = m11 - m10;
                const double top = m00 + fu * d_top;
                dv = (m10 + fu * d_bottom) - top;
                m = top + fv * dv;
                du = d_top + fv * (d_bottom - d_top);
            }
            const double r = 1.0 - m;
            const double j0 = du * scale, j1 = dv * scale, j2 = dv * qu - du * qv;
            cost += r * r;
            total += m;
            h00 += j0 * j0;
            h01 += j0 * j1;
            h02 += j0 * j2;
            h11 += j1 * j1;
            h12 += j1 * j2;
            h22 += j2 * j2;
            g0 += j0 * r;
            g1 += j1 * r;
            g2 += j2 * r;
        }
        result = Py_BuildValue("dd(dddddd)(ddd)", cost, n ? total / (double)n : 0.0, h00, h01,
                               h02, h11, h12, h22, g0, g1, g2);
    }
done:
    PyBuffer_Release(&beams);
    PyBuffer_Release(&field);
    return result;
}

static PyObject *sums(PyObject *self, PyObject *args) {
    (void)self;
    return accumulate(args, 0);
}

static const char sums_bicubic_doc[] =
    "sums_bicubic(field, beams, cos, sin, shift_u, shift_v, scale) -> (cost, mean, h, g)\n\n"
    "As sums, with M the Catmull-Rom bicubic interpolation over the 4 x 4 nearest cells\n"
    "(lookups clamped one cell in from the edge; the field at least 4 x 4).";

static PyObject *sums_bicubic(PyObject *self, PyObject *args) {
    (void)self;
    return accumulate(args, 1);
}

static PyMethodDef methods[] = {
    {"sums", sums, METH_VARARGS, sums_doc},
    {"sums_bicubic", sums_bicubic, METH_VARARGS, sums_bicubic_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    "services.mapping._bilinear",
    "One Gauss-Newton iteration's sums of the scan matcher (see matcher.py).",
    -1,
    methods,
    NULL,
    NULL,
    NULL,
    NULL,
};

PyMODINIT_FUNC PyInit__bilinear(void) { return PyModule_Create(&module); }
