/* Renders a unit cube (one hexahedron) through the C ABI and checks the image against the
 * geometry: in path-length mode the centre ray crosses the cube over length 1, the corner rays
 * miss it. Then a field update changes the volume image without rebuilding the topology, and
 * bad input gives an error naming the array while the session stays usable.
 * Exit status 0 on success; prints what failed otherwise. */
#include "shellmarch_insitu.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#ifdef SHELLMARCH_INSITU_MPI
#include <mpi.h>
#endif

#define CHECK(cond, ...)                                                                   \
  do {                                                                                     \
    if (!(cond)) {                                                                         \
      fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__);                                 \
      fprintf(stderr, __VA_ARGS__);                                                        \
      fprintf(stderr, "\n");                                                               \
      return 1;                                                                            \
    }                                                                                      \
  } while (0)

static const double XYZ[24] = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0,
                               0, 0, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1};
static const int64_t CELLS[8] = {0, 1, 2, 3, 4, 5, 6, 7};
static const int64_t OFFSETS[2] = {0, 8};
static const uint8_t TYPES[1] = {12};

static int run(shellmarch_session *s) {
  CHECK(shellmarch_session_add_part(s, 0, 8, XYZ, 8, 1, CELLS, OFFSETS, TYPES, NULL, NULL) == 0,
        "add_part: %s", shellmarch_session_error(s));
  CHECK(shellmarch_session_set_mesh(s) == 0, "set_mesh: %s", shellmarch_session_error(s));

  /* Path length along +y through the centre of the cube: 33 x 33 pixels, so pixel (16, 16)'s
   * ray passes through the target. */
  const double eye[3] = {0.5, -5.0, 0.5}, target[3] = {0.5, 0.5, 0.5};
  shellmarch_view *v = shellmarch_view_new();
  CHECK(shellmarch_view_camera(v, eye, target) == 0, "camera");
  CHECK(shellmarch_view_size(v, 33, 33) == 0, "size");
  CHECK(shellmarch_view_mode(v, 2) == 0, "mode");
  shellmarch_frame *f = NULL;
  CHECK(shellmarch_session_render(s, v, &f) == 0, "render: %s", shellmarch_session_error(s));
  const float *rgba = shellmarch_frame_rgba(f);
  CHECK(rgba != NULL && shellmarch_frame_width(f) == 33 && shellmarch_frame_height(f) == 33,
        "image on rank 0");
  const float *c = rgba + 4 * (16 * 33 + 16);
  /* f32 output of a length summed in f64: 1e-5 is many f32 ulps at 1. */
  CHECK(fabsf(c[0] - 1.0f) < 1e-5f && c[3] == 1.0f, "centre path length %g alpha %g", c[0], c[3]);
  CHECK(rgba[0] == 0.0f && rgba[3] == 0.0f, "corner pixel covered: %g %g", rgba[0], rgba[3]);
  CHECK(shellmarch_frame_timing(f, "frame") > 0.0, "frame timing");
  shellmarch_frame_free(f);

  /* Volume mode: the field x (0..1) against a field of 0 gives another image. */
  CHECK(shellmarch_view_mode(v, 0) == 0, "mode");
  CHECK(shellmarch_view_range(v, 0.0, 1.0) == 0, "range");
  CHECK(shellmarch_view_step(v, 0.05) == 0, "step");
  double zero[8] = {0}, x[8];
  for (int i = 0; i < 8; i++) x[i] = XYZ[3 * i];
  float a0 = 0, a1 = 0;
  for (int k = 0; k < 2; k++) {
    CHECK(shellmarch_session_set_field(s, "x", 0, k ? x : zero, 8) == 0, "set_field: %s",
          shellmarch_session_error(s));
    CHECK(shellmarch_session_render(s, v, &f) == 0, "render: %s", shellmarch_session_error(s));
    const float *p = shellmarch_frame_rgba(f) + 4 * (16 * 33 + 16);
    if (k) a1 = p[0]; else a0 = p[0];
    shellmarch_frame_free(f);
  }
  CHECK(a0 != a1, "the field change does not show: %g %g", a0, a1);
  CHECK(shellmarch_session_counter(s, "topology_builds") == 1, "topology rebuilt");
  CHECK(shellmarch_session_counter(s, "bvh_builds") == 1, "BVH rebuilt");
  CHECK(shellmarch_session_counter(s, "scalar_updates") == 2, "scalar updates");

  /* Bad input: a short field, an index out of range, a NaN coordinate. */
  CHECK(shellmarch_session_set_field(s, "x", 0, x, 7) == SHELLMARCH_EINPUT, "short field");
  CHECK(strstr(shellmarch_session_error(s), "x") != NULL, "message: %s",
        shellmarch_session_error(s));
  int64_t bad_cells[8] = {0, 1, 2, 3, 4, 5, 6, 8};
  shellmarch_session_add_part(s, 0, 8, XYZ, 8, 1, bad_cells, OFFSETS, TYPES, NULL, NULL);
  CHECK(shellmarch_session_set_mesh(s) == SHELLMARCH_EINPUT, "index out of range accepted");
  CHECK(strstr(shellmarch_session_error(s), "cells") != NULL, "message: %s",
        shellmarch_session_error(s));
  double nan_xyz[24];
  memcpy(nan_xyz, XYZ, sizeof nan_xyz);
  nan_xyz[13] = NAN;
  shellmarch_session_add_part(s, 0, 8, nan_xyz, 8, 1, CELLS, OFFSETS, TYPES, NULL, NULL);
  CHECK(shellmarch_session_set_mesh(s) == SHELLMARCH_EINPUT, "NaN accepted");
  CHECK(strstr(shellmarch_session_error(s), "positions") != NULL &&
            strstr(shellmarch_session_error(s), "vertex 4") != NULL,
        "message: %s", shellmarch_session_error(s));
  /* Still usable: the earlier mesh renders. */
  CHECK(shellmarch_session_render(s, v, &f) == 0, "render after errors: %s",
        shellmarch_session_error(s));
  shellmarch_frame_free(f);
  shellmarch_view_free(v);
  return 0;
}

int main(void) {
  shellmarch_session *s = NULL;
  int rc;
#ifdef SHELLMARCH_INSITU_MPI
  MPI_Init(NULL, NULL);
  rc = shellmarch_session_new(MPI_Comm_c2f(MPI_COMM_WORLD), 2, 2, &s);
#else
  rc = shellmarch_session_new(2, 2, &s);
#endif
  if (rc != 0) {
    fprintf(stderr, "FAIL session_new: %s\n", shellmarch_session_error(s));
    return 1;
  }
  rc = run(s);
  shellmarch_session_free(s);
#ifdef SHELLMARCH_INSITU_MPI
  MPI_Finalize();
#endif
  if (rc == 0) printf("c test: ok\n");
  return rc;
}
