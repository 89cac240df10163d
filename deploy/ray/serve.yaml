# flowdance on a running Ray cluster (Ray Serve):
#   export RAY_SERVE_ENABLE_HA_PROXY=1 FLOWDANCE_API_KEY=...
#   ray start --head                                 # and `ray start --address HEAD:6379` on the other machines
#   serve run deploy/ray/serve.yaml                  # or `serve deploy deploy/ray/serve.yaml` to leave it running
# then http://HEAD:8000 is the reward service's API (POST /reward, /tracks, /readyz, ...).
# RAY_SERVE_ENABLE_HA_PROXY=1 on every node before `ray start` (a cluster setting, not the app's):
# HAProxy on each node forwards every request straight to an HTTP server in the replica that takes
# it (Serve's direct ingress; ray[serve] brings the binary on Linux; elsewhere put haproxy on PATH or
# set RAY_SERVE_HAPROXY_BINARY_PATH). Without it Serve's Python proxy hands
# each request to a replica as an actor call, at about 2.5x the CPU per request (bench.ray_serve).
# With HAProxy every replica's HTTP server listens on all interfaces (HAProxy on other nodes must
# reach it): keep the nodes on a private network, as Ray asks anyway, and set FLOWDANCE_API_KEY,
# which each replica checks on every request whichever way it came.
# Every node needs flowdance installed with the `ray` extra (pip install '.[ray]', or
# docker/ray.Dockerfile) and the exported model at reward.model_dir (an absolute path).
# The same application runs on Kubernetes from deploy/kuberay/rayservice.yaml.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: flowdance
    route_prefix: /
    import_path: services.cluster.app:build_app
    # services.cluster.app.ClusterArgs; reward and flow take the services' settings (services/README.md),
    # over the FLOWDANCE_* variables the nodes were started with.
    args:
      reward:
        model_dir: /models
        # One onnxruntime thread per operator: replicas share a machine's cores.
        ort_intra_op_threads: 1
        # Load is Serve's autoscaler's to answer (more replicas); a replica refuses only past 1 s
        # of queued work. The plain service's 100 ms sheds much of the traffic of the longer Ray
        # path (proxy, handle) at its usual latency on small machines (bench.ray_serve).
        max_delay_ms: 1000
        # Nor a row limit learnt from one replica's throughput: the refusals would hide the load
        # from the autoscaler, which counts the requests in flight.
        adaptive_limit: false
      flow:
        flow_backend: dis
      # Autoscaling on requests in flight per reward replica, between these bounds. With GPUs each
      # replica takes one (gpus_per_replica: auto), so at most one replica per GPU starts.
      min_replicas: 1
      max_replicas: 2
      target_ongoing_requests: 8
      max_ongoing_requests: 64
      upscale_delay_s: 10
      downscale_delay_s: 120
      gpus_per_replica: auto
      cpus_per_replica: 1
      flow_replicas: 1
      flow_cpus_per_replica: 1
      track_board_size: 256
      track_board_mb: 4096
