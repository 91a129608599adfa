"""peeropt: synthetic-aperture peering through occlusion.

The public API is what this module re-exports; everything in the underscore modules may change.
"""

from ._autofocus import AutofocusResult as AutofocusResult
from ._autofocus import Peak as Peak
from ._autofocus import autofocus as autofocus
from ._cameras import Camera as Camera
from ._cameras import Intrinsics as Intrinsics
from ._cameras import Pose as Pose
from ._cameras import look_at as look_at
from ._cameras import pinhole_from_fov as pinhole_from_fov
from ._cameras import rotation_xyz as rotation_xyz
from ._errors import MaskError as MaskError
from ._errors import OutputExistsError as OutputExistsError
from ._errors import PeeroptError as PeeroptError
from ._errors import PeeroptWarning as PeeroptWarning
from ._errors import RecordingError as RecordingError
from ._errors import SurfaceError as SurfaceError
from ._integrate import Integral as Integral
from ._integrate import default_view as default_view
from ._integrate import focal_stack as focal_stack
from ._integrate import integrate as integrate
from ._integrate import integrate_arrays as integrate_arrays
from ._integrate import pinhole_view as pinhole_view
from ._integrate import stack_surfaces as stack_surfaces
from ._integrate import surface_points as surface_points
from ._integrate import view_camera as view_camera
from ._masks import depth_alpha as depth_alpha
from ._masks import ramp as ramp
from ._masks import vdvi as vdvi
from ._masks import vdvi_alpha as vdvi_alpha
from ._motions import MOTION_NAMES as MOTION_NAMES
from ._motions import Motion as Motion
from ._motions import axial_rotation as axial_rotation
from ._motions import diagonal_shift as diagonal_shift
from ._motions import horizontal_shift as horizontal_shift
from ._motions import lissajous as lissajous
from ._motions import motion_by_name as motion_by_name
from ._motions import ordered_points as ordered_points
from ._motions import polyline as polyline
from ._motions import vertical_shift as vertical_shift
from ._plan import Plan as Plan
from ._plan import PlanarReach as PlanarReach
from ._plan import PlanError as PlanError
from ._plan import plan as plan
from ._plan import write_plan as write_plan
from ._recordings import Recording as Recording
from ._recordings import load_recording as load_recording
from ._recordings import save_recording as save_recording
from ._sharpness import MEASURES as MEASURES
from ._sharpness import estimate_view_noise as estimate_view_noise
from ._sharpness import focus_map as focus_map
from ._sharpness import focus_measure as focus_measure
from ._sharpness import valid_mask as valid_mask
from ._surfaces import Cylinder as Cylinder
from ._surfaces import HalfSphere as HalfSphere
from ._surfaces import Plane as Plane
from ._surfaces import Sphere as Sphere
from ._surfaces import Surface as Surface
from ._surfaces import surface_from_dict as surface_from_dict
from ._surfaces import surface_to_dict as surface_to_dict
from ._visibility import VisibilityStats as VisibilityStats
from ._visibility import effective_views as effective_views
from ._visibility import expected_visible_fraction as expected_visible_fraction
from ._visibility import occupancy_field as occupancy_field
from ._visibility import recording_visibility as recording_visibility
from ._visibility import soft_visibility as soft_visibility
from ._visibility import target_points as target_points
from ._visibility import visibility_matrix as visibility_matrix
from ._visibility import visibility_stats as visibility_stats
from ._visibility import visibility_variance as visibility_variance

__version__ = "0.1.0"
