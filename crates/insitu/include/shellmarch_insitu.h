/* shellmarch in-situ rendering: the C ABI of crates/insitu (src/capi.rs).
 *
 * Link with libshellmarch_insitu.so (-lshellmarch_insitu). Define SHELLMARCH_INSITU_MPI when the
 * library was built with the `mpi` feature (shellmarch_has_mpi() returns 1): then
 * shellmarch_session_new takes a communicator.
 *
 * Every function returning int returns a status: SHELLMARCH_OK (0) or one of the codes below;
 * shellmarch_session_error(s) is the message of the session's last failed call. Calls marked
 * collective are made by every rank in the same order; an error on one rank is returned on all
 * of them, and the session stays usable. Arrays are copied or read during the call only.
 */
#ifndef SHELLMARCH_INSITU_H
#define SHELLMARCH_INSITU_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SHELLMARCH_OK 0
#define SHELLMARCH_EINPUT 1      /* bad solver input: an array's length, an index, a NaN, a cell type */
#define SHELLMARCH_EOTHER_RANK 2 /* another rank failed; the message is its error */
#define SHELLMARCH_ERENDER 3     /* rendering or writing failed */
#define SHELLMARCH_EUSAGE 4      /* null pointer, no mesh yet, unknown name or value */
#define SHELLMARCH_EPANIC 5      /* internal error (a bug) */

typedef struct CSession shellmarch_session;
typedef struct CView shellmarch_view;
typedef struct CFrame shellmarch_frame;

/* 1 when the library was built with MPI, else 0. */
int32_t shellmarch_has_mpi(void);

/* backend: 0 auto, 1 vulkan, 2 cpu. threads: the session's thread count (0: one per core).
 * *out is set even on failure (the error is then its message); free it with
 * shellmarch_session_free. With MPI, comm is the communicator's Fortran handle
 * (MPI_Comm_c2f(comm) in C; the integer communicator in Fortran); the session works on a
 * duplicate and never initialises, finalises or aborts MPI. Collective. */
#ifdef SHELLMARCH_INSITU_MPI
int32_t shellmarch_session_new(int32_t comm, int32_t backend, int32_t threads, shellmarch_session **out);
#else
int32_t shellmarch_session_new(int32_t backend, int32_t threads, shellmarch_session **out);
#endif

/* The message of the last failed call ("" after a successful one); valid until the next call. */
const char *shellmarch_session_error(const shellmarch_session *s);
/* Copies the message into buf (at most cap bytes, NUL-terminated); returns its length + 1. */
int64_t shellmarch_session_error_copy(const shellmarch_session *s, char *buf, int64_t cap);

/* Adds a part (cluster) of this rank's mesh for the next set_mesh / set_positions. xyz:
 * 3*npoints coordinates, double (precision 8) or float (precision 4). VTK cells: types[ncells]
 * (10 tet, 11 voxel, 12 hex, 13 wedge, 14 pyramid), offsets[ncells + 1] from 0 into cells,
 * vertex indices from 0 in VTK order. global_ids[npoints] and ghost[ncells] (non-zero: not
 * rendered) may be NULL. id: unique over all ranks. */
int32_t shellmarch_session_add_part(shellmarch_session *s, uint32_t id, int64_t npoints,
                                    const void *xyz, int32_t precision, int64_t ncells,
                                    const int64_t *cells, const int64_t *offsets,
                                    const uint8_t *types, const uint64_t *global_ids,
                                    const uint8_t *ghost);
/* Hands the added parts over: validation, topology, shells and BVH are built once. Collective. */
int32_t shellmarch_session_set_mesh(shellmarch_session *s);
/* The added parts (same connectivity) with new positions: rebuilds bounds and the BVH only.
 * Collective. */
int32_t shellmarch_session_set_positions(shellmarch_session *s);
/* Replaces the rendered field: association 0 per vertex, 1 per cell (the parts' cell order);
 * values: every part's values one after the other, n in all. Nothing else is rebuilt.
 * Collective. */
int32_t shellmarch_session_set_field(shellmarch_session *s, const char *name, int32_t association,
                                     const double *values, int64_t n);
/* Counter name: topology_builds, bvh_builds, bvh_refits, scalar_updates, position_updates, device_uploads,
 * device_scalar_uploads, frames. -1 if unknown. */
int64_t shellmarch_session_counter(const shellmarch_session *s, const char *name);
void shellmarch_session_free(shellmarch_session *s);

/* Views: defaults 512 x 512, a camera framing the mesh, "Cool to Warm" over the field's range,
 * volume mode with half the median edge as step. */
shellmarch_view *shellmarch_view_new(void);
int32_t shellmarch_view_camera(shellmarch_view *v, const double eye[3], const double target[3]);
int32_t shellmarch_view_size(shellmarch_view *v, uint32_t width, uint32_t height);
int32_t shellmarch_view_range(shellmarch_view *v, double lo, double hi);
int32_t shellmarch_view_preset(shellmarch_view *v, const char *name);
int32_t shellmarch_view_unit_distance(shellmarch_view *v, double d);
int32_t shellmarch_view_step(shellmarch_view *v, double step);
/* 0 volume, 1 exact, 2 path length, 3 element count */
int32_t shellmarch_view_mode(shellmarch_view *v, int32_t mode);
void shellmarch_view_free(shellmarch_view *v);

/* Renders v; *out gets the frame (the image on rank 0). Collective. */
int32_t shellmarch_session_render(shellmarch_session *s, const shellmarch_view *v,
                                  shellmarch_frame **out);
uint32_t shellmarch_frame_width(const shellmarch_frame *f);  /* 0 on ranks other than 0 */
uint32_t shellmarch_frame_height(const shellmarch_frame *f); /* 0 on ranks other than 0 */
/* Premultiplied linear RGBA, 4 floats per pixel, rows from the top; NULL on ranks other than 0. */
const float *shellmarch_frame_rgba(const shellmarch_frame *f);
/* Depth of the nearest fragment (+inf where none); NULL on ranks other than 0. */
const float *shellmarch_frame_depth(const shellmarch_frame *f);
/* Seconds of stage name on this rank ("frame", "upload", ...), or -1. */
double shellmarch_frame_timing(const shellmarch_frame *f, const char *name);
/* Writes a PNG on rank 0 (a no-op elsewhere); errors go to s. */
int32_t shellmarch_frame_write_png(shellmarch_session *s, const shellmarch_frame *f, const char *path);
void shellmarch_frame_free(shellmarch_frame *f);

#ifdef __cplusplus
}
#endif
#endif
