! shellmarch in-situ rendering for Fortran: bind(C) interfaces to the C ABI
! (include/shellmarch_insitu.h; the same functions, statuses and rules). Compile with the
! preprocessor (gfortran -cpp) and -DSHELLMARCH_INSITU_MPI when the library has MPI: then
! shellmarch_session_new takes the communicator (an integer, e.g. MPI_COMM_WORLD).
! Strings passed in end with c_null_char; indices in cells are from 0.
module shellmarch_insitu
  use, intrinsic :: iso_c_binding
  implicit none
  integer(c_int32_t), parameter :: SHELLMARCH_OK = 0, SHELLMARCH_EINPUT = 1, &
       SHELLMARCH_EOTHER_RANK = 2, SHELLMARCH_ERENDER = 3, SHELLMARCH_EUSAGE = 4, &
       SHELLMARCH_EPANIC = 5

  interface
#ifdef SHELLMARCH_INSITU_MPI
    function shellmarch_session_new(comm, backend, threads, out) bind(C)
      import :: c_int32_t, c_ptr
      integer(c_int32_t), value :: comm, backend, threads
      type(c_ptr) :: out
      integer(c_int32_t) :: shellmarch_session_new
    end function
#else
    function shellmarch_session_new(backend, threads, out) bind(C)
      import :: c_int32_t, c_ptr
      integer(c_int32_t), value :: backend, threads
      type(c_ptr) :: out
      integer(c_int32_t) :: shellmarch_session_new
    end function
#endif
    function shellmarch_has_mpi() bind(C)
      import :: c_int32_t
      integer(c_int32_t) :: shellmarch_has_mpi
    end function
    function shellmarch_session_error_copy(s, buf, cap) bind(C)
      import :: c_ptr, c_char, c_int64_t
      type(c_ptr), value :: s
      character(kind=c_char) :: buf(*)
      integer(c_int64_t), value :: cap
      integer(c_int64_t) :: shellmarch_session_error_copy
    end function
    function shellmarch_session_add_part(s, id, npoints, xyz, precision, ncells, cells, &
         offsets, types, global_ids, ghost) bind(C)
      import :: c_ptr, c_int32_t, c_int64_t, c_int8_t
      type(c_ptr), value :: s
      integer(c_int32_t), value :: id, precision
      integer(c_int64_t), value :: npoints, ncells
      type(c_ptr), value :: xyz
      integer(c_int64_t) :: cells(*), offsets(*)
      integer(c_int8_t) :: types(*)
      type(c_ptr), value :: global_ids, ghost
      integer(c_int32_t) :: shellmarch_session_add_part
    end function
    function shellmarch_session_set_mesh(s) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: s
      integer(c_int32_t) :: shellmarch_session_set_mesh
    end function
    function shellmarch_session_set_positions(s) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: s
      integer(c_int32_t) :: shellmarch_session_set_positions
    end function
    function shellmarch_session_set_field(s, name, association, values, n) bind(C)
      import :: c_ptr, c_char, c_int32_t, c_int64_t, c_double
      type(c_ptr), value :: s
      character(kind=c_char) :: name(*)
      integer(c_int32_t), value :: association
      real(c_double) :: values(*)
      integer(c_int64_t), value :: n
      integer(c_int32_t) :: shellmarch_session_set_field
    end function
    function shellmarch_session_counter(s, name) bind(C)
      import :: c_ptr, c_char, c_int64_t
      type(c_ptr), value :: s
      character(kind=c_char) :: name(*)
      integer(c_int64_t) :: shellmarch_session_counter
    end function
    subroutine shellmarch_session_free(s) bind(C)
      import :: c_ptr
      type(c_ptr), value :: s
    end subroutine
    function shellmarch_view_new() bind(C)
      import :: c_ptr
      type(c_ptr) :: shellmarch_view_new
    end function
    function shellmarch_view_camera(v, eye, target) bind(C)
      import :: c_ptr, c_double, c_int32_t
      type(c_ptr), value :: v
      real(c_double) :: eye(3), target(3)
      integer(c_int32_t) :: shellmarch_view_camera
    end function
    function shellmarch_view_size(v, width, height) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: v
      integer(c_int32_t), value :: width, height
      integer(c_int32_t) :: shellmarch_view_size
    end function
    function shellmarch_view_range(v, lo, hi) bind(C)
      import :: c_ptr, c_double, c_int32_t
      type(c_ptr), value :: v
      real(c_double), value :: lo, hi
      integer(c_int32_t) :: shellmarch_view_range
    end function
    function shellmarch_view_preset(v, name) bind(C)
      import :: c_ptr, c_char, c_int32_t
      type(c_ptr), value :: v
      character(kind=c_char) :: name(*)
      integer(c_int32_t) :: shellmarch_view_preset
    end function
    function shellmarch_view_unit_distance(v, d) bind(C)
      import :: c_ptr, c_double, c_int32_t
      type(c_ptr), value :: v
      real(c_double), value :: d
      integer(c_int32_t) :: shellmarch_view_unit_distance
    end function
    function shellmarch_view_step(v, step) bind(C)
      import :: c_ptr, c_double, c_int32_t
      type(c_ptr), value :: v
      real(c_double), value :: step
      integer(c_int32_t) :: shellmarch_view_step
    end function
    function shellmarch_view_mode(v, mode) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: v
      integer(c_int32_t), value :: mode
      integer(c_int32_t) :: shellmarch_view_mode
    end function
    subroutine shellmarch_view_free(v) bind(C)
      import :: c_ptr
      type(c_ptr), value :: v
    end subroutine
    function shellmarch_session_render(s, v, out) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: s, v
      type(c_ptr) :: out
      integer(c_int32_t) :: shellmarch_session_render
    end function
    function shellmarch_frame_width(f) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: f
      integer(c_int32_t) :: shellmarch_frame_width
    end function
    function shellmarch_frame_height(f) bind(C)
      import :: c_ptr, c_int32_t
      type(c_ptr), value :: f
      integer(c_int32_t) :: shellmarch_frame_height
    end function
    function shellmarch_frame_rgba(f) bind(C)
      import :: c_ptr
      type(c_ptr), value :: f
      type(c_ptr) :: shellmarch_frame_rgba
    end function
    function shellmarch_frame_depth(f) bind(C)
      import :: c_ptr
      type(c_ptr), value :: f
      type(c_ptr) :: shellmarch_frame_depth
    end function
    function shellmarch_frame_timing(f, name) bind(C)
      import :: c_ptr, c_char, c_double
      type(c_ptr), value :: f
      character(kind=c_char) :: name(*)
      real(c_double) :: shellmarch_frame_timing
    end function
    function shellmarch_frame_write_png(s, f, path) bind(C)
      import :: c_ptr, c_char, c_int32_t
      type(c_ptr), value :: s, f
      character(kind=c_char) :: path(*)
      integer(c_int32_t) :: shellmarch_frame_write_png
    end function
    subroutine shellmarch_frame_free(f) bind(C)
      import :: c_ptr
      type(c_ptr), value :: f
    end subroutine
  end interface

contains

  ! The session's last error message as a Fortran string (trimmed).
  function shellmarch_error(s) result(msg)
    type(c_ptr), intent(in) :: s
    character(len=:), allocatable :: msg
    character(kind=c_char) :: buf(1024)
    integer(c_int64_t) :: n
    integer :: i
    n = shellmarch_session_error_copy(s, buf, int(size(buf), c_int64_t))
    n = min(n - 1, int(size(buf) - 1, c_int64_t))
    allocate(character(len=max(n, 0_c_int64_t)) :: msg)
    do i = 1, int(n)
      msg(i:i) = buf(i)
    end do
  end function
end module shellmarch_insitu
