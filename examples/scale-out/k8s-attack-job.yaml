# STRIVE scenarios at scale on Kubernetes: an Indexed Job runs one pod per shard; each writes
# its shard directory to a shared volume. When the Job completes, merge:
#   kubectl apply -f examples/scale-out/k8s-attack-job.yaml
#   kubectl wait --for=condition=complete job/motionkit-attack --timeout=4h
#   kubectl run motionkit-merge --rm -i --restart=Never --image=motionkit:latest \
#     --overrides='{"spec":{"volumes":[{"name":"out","persistentVolumeClaim":{"claimName":"motionkit-out"}}],"containers":[{"name":"m","image":"motionkit:latest","args":["merge","--from","/out/attack/shard-0","/out/attack/shard-1","/out/attack/shard-2","/out/attack/shard-3","--out","/out/attack/all"],"volumeMounts":[{"name":"out","mountPath":"/out"}]}]}}'
# The image is the repository's Dockerfile (docker build -t motionkit:latest .); the claim
# `motionkit-out` is a ReadWriteMany volume. JOB_COMPLETION_INDEX is the pod's shard, 0-based.
apiVersion: batch/v1
kind: Job
metadata:
  name: motionkit-attack
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 8
  template:
    spec:
      restartPolicy: OnFailure
      volumes:
        - name: out
          persistentVolumeClaim:
            claimName: motionkit-out
      containers:
        - name: attack
          image: motionkit:latest
          command: ["sh", "-c"]
          args:
            - >-
              dir=/out/attack/shard-$JOB_COMPLETION_INDEX;
              resume=; [ -f $dir/summary.json ] && resume=--resume;
              exec motionkit -q --threads 2 --seed 0 strive attack --planner rule --scenes 200
              --shard $JOB_COMPLETION_INDEX/4 --out $dir $resume
          resources:
            requests: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - name: out
              mountPath: /out
