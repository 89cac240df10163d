# flowdance on Kubernetes with KubeRay (https://docs.ray.io/en/latest/cluster/kubernetes/):
#   kubectl apply -f deploy/kuberay/rayservice.yaml
# then the reward service's API is the Service flowdance-serve-svc, port 8000.
# Needs the KubeRay operator, an image built from docker/ray.Dockerfile pushed where the cluster
# pulls from (set `image:` below), GPU nodes with the NVIDIA device plugin, and a volume claim
# flowdance-models holding the exported model (python -m dance.reward.export --out ...).
# serveConfigV2 is the application of deploy/ray/serve.yaml (tests/test_deploy.py keeps them equal).
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: flowdance
spec:
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
    applications:
      - name: flowdance
        route_prefix: /
        import_path: services.cluster.app:build_app
        args:
          reward:
            model_dir: /models
            ort_intra_op_threads: 1
            max_delay_ms: 1000
            # As in deploy/ray/serve.yaml: load is the autoscaler's to answer, so a 1 s bound and no
            # row limit learnt from one replica's throughput.
            adaptive_limit: false
          flow:
            flow_backend: dis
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
  rayClusterConfig:
    rayVersion: "2.60.0"
    # Adds GPU workers (up to maxReplicas) when the Serve autoscaler asks for replicas that do not fit.
    enableInTreeAutoscaling: true
    headGroupSpec:
      # No replicas on the head: it runs the Serve controller, HAProxy and the dashboard.
      rayStartParams:
        num-cpus: "0"
        dashboard-host: 0.0.0.0
      template:
        spec:
          containers:
            - name: ray-head
              image: flowdance-ray:latest
              # On every node: HAProxy forwards requests straight to the replicas (deploy/ray/serve.yaml).
              env:
                - {name: RAY_SERVE_ENABLE_HA_PROXY, value: "1"}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8000, name: serve}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: models, mountPath: /models, readOnly: true}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: flowdance-models, readOnly: true}
    workerGroupSpecs:
      # One reward replica per GPU worker, and the flow replica on the workers' CPUs.
      - groupName: gpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 2
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: flowdance-ray:latest
                env:
                  - {name: RAY_SERVE_ENABLE_HA_PROXY, value: "1"}
                ports:
                  - {containerPort: 8000, name: serve}
                resources:
                  requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
                # Ready once the application answers /readyz through this node's HAProxy: its model is
                # loaded and warmed up and the flow deployment answers.
                readinessProbe:
                  httpGet: {path: /readyz, port: 8000}
                  periodSeconds: 5
                  failureThreshold: 3
                volumeMounts:
                  - {name: models, mountPath: /models, readOnly: true}
            volumes:
              - name: models
                persistentVolumeClaim: {claimName: flowdance-models, readOnly: true}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
