# Dataset registry: one entry per source dataset. `id` is stable and APPEND-ONLY (stored in shards).
#   adapter:       ingest adapter (pipeline/logs): ros1_bag | ros2_mcap | gnm_folder, or a release
#                  layout's reader (pipeline/logs/releases): coda | egowalk | frodobots | navsim |
#                  physical_ai_av
#   embodiment:    name from schemas/embodiments.yaml
#   topics:        per role, candidate topic names; the first one present in a log is used
#   camera:        model family, nominal rate, and where calibration comes from
#                  (per_instance: calibration/<robot_instance>.json next to the logs; file: a path;
#                  none: no calibration exists, the frames are taken as a distortion-free pinhole
#                  with horizontal field of view assumed_hfov_deg, centred, level, looking ahead;
#                  release: the release's own files carry it, read by its adapter);
#                  mount: {x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad} on the robot base, for
#                  calibrations that carry none (camera_info, Kalibr, none, most releases);
#                  view_pitch_down_deg: the view's tilt below level (absent: 15);
#                  view_hfov_deg: the 352x128 view's horizontal field of view, so every robot of
#                  the dataset gives the same view (absent: derived from each camera, see
#                  pipeline/video/view.py: 120 for fisheye, native rounded down to 5 for pinhole)
#   normalization: scale_m: null = computed from data (quantile of the 4 s horizon extent);
#                  a number overrides it (metres)
#   tf_frames:     [parent, child] when the odom topic is tf (tf2_msgs/TFMessage)
#   context_stride: ticks between the 11 context frames (default 1 = 20 Hz); a slower camera can
#                  set its frame period in ticks so the context frames are distinct
#   heading:       pose (default): the pose's yaw is the robot's heading; travel: the pose turns
#                  with something else (a head-worn camera), heading is the direction of travel
#   split:         train | val | eval | test: every episode of the dataset in that split (absent:
#                  params.split's seeded hash; a source's own split or split_list wins)
# A build spec may add datasets (ids from 1000) or override these in its `datasets:` section.
datasets:
  fleet:
    id: 0
    adapter: ros2_mcap
    embodiment: fleet_delivery
    topics:
      video: [/camera/front/h264, /camera/image_h264]
      odom: [/odom, /odometry/filtered]
      gps: [/gps/fix, /fix]
      control_mode: [/control_mode]
      plan: [/planner/path, /plan]
    camera: {model: opencv_fisheye, rate_hz: 20, encoding: h264, calibration: per_instance}
    normalization: {quantile: 0.95, scale_m: null}
  scand_jackal:
    id: 1
    adapter: ros1_bag
    embodiment: jackal
    topics:
      image: [/camera/rgb/image_raw/compressed, /camera/rgb/image_raw]
      odom: [/jackal_velocity_controller/odom, /odom]
    camera: {model: pinhole_radtan, rate_hz: 15, encoding: jpeg, calibration: per_instance, view_hfov_deg: 60}
    normalization: {quantile: 0.95, scale_m: null}
  scand_spot:
    id: 2
    adapter: ros1_bag
    embodiment: spot
    topics:
      image: [/image_raw/compressed, /image_raw]
      odom: [/odom, /spot/odometry]
    camera: {model: pinhole_radtan, rate_hz: 10, encoding: jpeg, calibration: per_instance, view_hfov_deg: 60}
    normalization: {quantile: 0.95, scale_m: null}
  sacson:
    id: 3
    adapter: ros1_bag
    embodiment: sacson_robot
    topics:
      image: [/fisheye_image/compressed, /fisheye_image]
      odom: [/odometry, /odom]
    camera: {model: dual_fisheye, rate_hz: 15, encoding: jpeg, calibration: per_instance}
    normalization: {quantile: 0.95, scale_m: null}
  gnm_processed:
    # GNM/ViNT's processed layout: one folder per trajectory, traj_data.pkl + 0.jpg, 1.jpg ... at
    # 4 Hz, no timestamps, no calibration (the GNM pipeline centre-crops without undistorting).
    id: 4
    adapter: gnm_folder
    embodiment: jackal
    topics: {image: [images], odom: [traj_data]}
    camera: {model: pinhole_radtan, rate_hz: 4, encoding: jpeg, calibration: none, assumed_hfov_deg: 90,
             view_hfov_deg: 80}
    normalization: {quantile: 0.95, scale_m: null}
    context_stride: 5
  musohu:
    # MuSoHu (GMU RobotiXX): ROS1 bags from a helmet a walking person wears (record.py's topic list).
    # ZED2 at HD720 30 Hz (zed2.yaml), its rectified left ('rgb') image: a distortion-free pinhole
    # whose camera_info is in the bag; /zed2/zed_node/odom is the helmet's VIO pose (odom ->
    # base_link), so it turns with the head: the heading is the direction of travel. Mount: the
    # ZED on the helmet's front, ~1.75 m up, pitched ~10 deg down (the bag has no base frame).
    id: 5
    adapter: ros1_bag
    embodiment: human_walking
    topics:
      image: [/zed2/zed_node/rgb/image_rect_color/compressed, /zed2/zed_node/left/image_rect_color/compressed,
              /zed2/zed_node/rgb/image_rect_color]
      odom: [/zed2/zed_node/odom]
    camera: {model: pinhole_radtan, rate_hz: 30, encoding: jpeg, calibration: per_instance,
             mount: {x_m: 0.0, y_m: 0.0, z_m: 1.75, roll_rad: 0.0, pitch_rad: 0.17, yaw_rad: 0.0},
             view_pitch_down_deg: 15}
    normalization: {quantile: 0.95, scale_m: null}
    heading: travel
  gnd:
    # GND (GMU, ICRA 2025): ROS1 bags of a Jackal on ten campuses (the devkit README's topics):
    # RealSense colour /camera/color/image_raw/compressed (640x480 30 Hz, near-zero distortion,
    # camera_info on /camera/camera_info), robot_localization's /odometry/filtered (50 Hz) and GPS
    # as sensor_msgs/NavSatFix (gps/fix in the devkit's navsat launch). Mount: the colour camera
    # on the Jackal's front plate ~0.45 m up, pitched ~6 deg down.
    id: 6
    adapter: ros1_bag
    embodiment: jackal
    topics:
      image: [/camera/color/image_raw/compressed, /camera/color/image_raw]
      odom: [/odometry/filtered]
      gps: [/gps/fix, /navsat/fix, /mavros/global_position/global]
    camera: {model: pinhole_radtan, rate_hz: 30, encoding: jpeg, calibration: per_instance,
             mount: {x_m: 0.18, y_m: 0.0, z_m: 0.45, roll_rad: 0.0, pitch_rad: 0.10, yaw_rad: 0.0},
             view_pitch_down_deg: 5}
    normalization: {quantile: 0.95, scale_m: null}
  coda:
    id: 7
    adapter: coda
    embodiment: clearpath_husky
    topics: {image: [cam0], odom: [poses]}
    # The rectified cam0 (2d_rect, a pinhole) is 9 deg down (DATA_REPORT.md's os1-to-cam0 example).
    camera: {model: pinhole_radtan, rate_hz: 10, encoding: jpeg, calibration: release, view_pitch_down_deg: 9}
    normalization: {quantile: 0.95, scale_m: null}
    context_stride: 2
  egowalk:
    # EgoWalk/trajectories: data/<name>.parquet (the log) + video/rgb/<name>__rgb.mp4 + meta/*.json,
    # 5 Hz. A chest-worn ZED X, level (the authors' own projection takes it so), its height per
    # trajectory in meta/heights.json (the mount below: the walkers' typical 1.3 m, for a
    # trajectory it lacks). Chest-worn: the pose turns with the torso, so heading: pose.
    id: 8
    adapter: egowalk
    embodiment: human_walking
    topics: {image: [video], odom: [odometry]}
    camera: {model: pinhole_rational, rate_hz: 5, encoding: h264, calibration: release,
             mount: {x_m: 0.0, y_m: 0.0, z_m: 1.3, roll_rad: 0.0, pitch_rad: 0.0, yaw_rad: 0.0}}
    normalization: {quantile: 0.95, scale_m: null}
    context_stride: 4
  frodobots:
    id: 9
    adapter: frodobots
    embodiment: earth_rover
    topics: {image: [front_camera], odom: [odometry], gps: [gps]}
    # No official calibration: the EarthRover front camera (1024x576 at 20 Hz) taken as a pinhole of
    # ~90 deg (fx ~521 px at 1024 wide in a user's ORB-SLAM3 fit, SlamMate/vSLAM-on-FrodoBots-2K),
    # level on a ~0.25 m tall robot; the view tilts only 5 deg down so it shows the way ahead.
    camera: {model: pinhole_radtan, rate_hz: 20, encoding: h264, calibration: none, assumed_hfov_deg: 90,
             mount: {x_m: 0.10, y_m: 0.0, z_m: 0.25, roll_rad: 0.0, pitch_rad: 0.0, yaw_rad: 0.0},
             view_pitch_down_deg: 5}
    normalization: {quantile: 0.95, scale_m: null}
  navsim:
    id: 10
    adapter: navsim
    embodiment: passenger_car
    topics: {image: [CAM_F0], odom: [ego_pose]}
    # CAM_F0 sits ~1.5 m up, level: 5 deg down keeps the road from ~5 m to the horizon in view
    # (the 4 s horizon at city speed reaches 40 m); the mount comes with the release calibration.
    camera: {model: pinhole_radtan, rate_hz: 2, encoding: jpeg, calibration: release, view_pitch_down_deg: 5}
    normalization: {quantile: 0.95, scale_m: null}
    context_stride: 10  # 2 Hz frames: one source frame per 10 ticks, so the 11 context frames differ
  physical_ai_av:
    id: 11
    adapter: physical_ai_av
    embodiment: passenger_car
    topics: {image: [camera_front_wide_120fov], odom: [egomotion]}
    # f-theta front-wide camera behind the windshield (Hyperion 8): the release's calibration
    # carries lens and mount; the mount here is only a fallback. A car's camera sits 1.4-1.5 m up
    # and sees the road far ahead: a 5 degree tilt keeps the hood out and the horizon in. The view
    # is 110 degrees wide: at the lens's full 120 the stretched pinhole edges reach 39.8 dB of the
    # supersampled oracle, at 110 40.5 dB (tests/pipeline/logs/test_release_physical_ai_av.py).
    camera:
      model: ftheta
      rate_hz: 30
      encoding: h264
      calibration: release
      view_hfov_deg: 110
      mount: {x_m: 1.7, y_m: 0.0, z_m: 1.45, roll_rad: 0.0, pitch_rad: 0.03, yaw_rad: 0.0}
      view_pitch_down_deg: 5
    normalization: {quantile: 0.95, scale_m: null}
