! Renders a unit cube (one hexahedron) from Fortran through the shellmarch_insitu module and
! checks the image against the geometry: in path-length mode the centre ray crosses the cube
! over length 1 and a corner ray misses it; a short field array is refused, naming the field.
program render_cube
  use, intrinsic :: iso_c_binding
  use shellmarch_insitu
#ifdef SHELLMARCH_INSITU_MPI
  use mpi
#endif
  implicit none
  type(c_ptr) :: s, v, f, p
  real(c_double), target :: xyz(24)
  integer(c_int64_t) :: cells(8), offsets(2)
  integer(c_int8_t) :: types(1)
  real(c_double) :: eye(3), target(3), field(8)
  real(c_float), pointer :: rgba(:)
  integer :: rc, i, centre, ierr

  xyz = [0d0,0d0,0d0, 1d0,0d0,0d0, 1d0,1d0,0d0, 0d0,1d0,0d0, &
         0d0,0d0,1d0, 1d0,0d0,1d0, 1d0,1d0,1d0, 0d0,1d0,1d0]
  cells = [(int(i, c_int64_t), i = 0, 7)]
  offsets = [0_c_int64_t, 8_c_int64_t]
  types = [12_c_int8_t]
#ifdef SHELLMARCH_INSITU_MPI
  call MPI_Init(ierr)
  rc = shellmarch_session_new(int(MPI_COMM_WORLD, c_int32_t), 2, 2, s)
#else
  ierr = 0
  rc = shellmarch_session_new(2, 2, s)
#endif
  call check(rc == 0, 'session_new')
  rc = shellmarch_session_add_part(s, 0, 8_c_int64_t, c_loc(xyz), 8, 1_c_int64_t, cells, &
       offsets, types, c_null_ptr, c_null_ptr)
  call check(rc == 0, 'add_part')
  call check(shellmarch_session_set_mesh(s) == 0, 'set_mesh')

  v = shellmarch_view_new()
  eye = [0.5d0, -5d0, 0.5d0]
  target = [0.5d0, 0.5d0, 0.5d0]
  call check(shellmarch_view_camera(v, eye, target) == 0, 'camera')
  call check(shellmarch_view_size(v, 33, 33) == 0, 'size')
  call check(shellmarch_view_mode(v, 2) == 0, 'mode')
  call check(shellmarch_session_render(s, v, f) == 0, 'render')
  call check(shellmarch_frame_width(f) == 33, 'width')
  p = shellmarch_frame_rgba(f)
  call c_f_pointer(p, rgba, [4 * 33 * 33])
  ! Pixel (16, 16) from 0, row-major: its ray passes through the target.
  centre = 4 * (16 * 33 + 16)
  ! f32 output of a length summed in f64: 1e-5 is many f32 ulps at 1.
  call check(abs(rgba(centre + 1) - 1.0) < 1e-5 .and. rgba(centre + 4) == 1.0, 'centre path length')
  call check(rgba(1) == 0.0 .and. rgba(4) == 0.0, 'corner pixel empty')
  call shellmarch_frame_free(f)

  field = xyz(1:24:3)
  call check(shellmarch_session_set_field(s, 'x'//c_null_char, 0, field, 8_c_int64_t) == 0, 'set_field')
  rc = shellmarch_session_set_field(s, 'x'//c_null_char, 0, field, 7_c_int64_t)
  call check(rc == SHELLMARCH_EINPUT, 'short field refused')
  call check(index(shellmarch_error(s), 'field `x`') > 0, 'message names the field: '//shellmarch_error(s))
  call check(shellmarch_session_counter(s, 'topology_builds'//c_null_char) == 1, 'topology once')
  call shellmarch_view_free(v)
  call shellmarch_session_free(s)
#ifdef SHELLMARCH_INSITU_MPI
  call MPI_Finalize(ierr)
#endif
  print '(a)', 'fortran test: ok'

contains
  subroutine check(ok, what)
    logical, intent(in) :: ok
    character(len=*), intent(in) :: what
    if (.not. ok) then
      print '(a)', 'FAIL '//what
      stop 1
    end if
  end subroutine
end program render_cube
