# The sharded layout's shards (kustomize overlay deploy/k8s/sharded): regions hashed over two
# tracker shards and two deconflict shards (--shard k/2), each shard a Deployment of 2 replicas:
# an active and a hot standby (services/common/shards.py, services/deconflict/shards.py). Every
# instance computes the same owner for a region from its name; a drone is commanded by the shard
# of the region its twin is in and handed over, with its state and a higher epoch, when it
# crosses. Scale out: more shards (--shard k/N on N Deployments), the same image and config.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-tracker-0-of-2
  namespace: dacm
  labels:
    app: dacm-tracker
    shard: 0-of-2
spec:
  replicas: 2
  selector:
    matchLabels:
      app: dacm-tracker
      shard: 0-of-2
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: dacm-tracker
        shard: 0-of-2
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: tracker
        image: dacm:latest
        args:
        - tracker
        - --shard
        - 0/2
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/tracker.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/tracker.key
        envFrom:
        - secretRef:
            name: dacm-secrets
        volumeMounts:
        - name: config
          mountPath: /etc/dacm/site.toml
          subPath: site.toml
        - name: tls
          mountPath: /etc/dacm/tls
          readOnly: true
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          readOnlyRootFilesystem: true
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            memory: 1Gi
        ports:
        - containerPort: 9100
          name: metrics
      volumes:
      - name: config
        configMap:
          name: dacm-config
      - name: tls
        secret:
          secretName: dacm-tls
          defaultMode: 256
      terminationGracePeriodSeconds: 10
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-tracker-1-of-2
  namespace: dacm
  labels:
    app: dacm-tracker
    shard: 1-of-2
spec:
  replicas: 2
  selector:
    matchLabels:
      app: dacm-tracker
      shard: 1-of-2
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: dacm-tracker
        shard: 1-of-2
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: tracker
        image: dacm:latest
        args:
        - tracker
        - --shard
        - 1/2
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/tracker.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/tracker.key
        envFrom:
        - secretRef:
            name: dacm-secrets
        volumeMounts:
        - name: config
          mountPath: /etc/dacm/site.toml
          subPath: site.toml
        - name: tls
          mountPath: /etc/dacm/tls
          readOnly: true
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          readOnlyRootFilesystem: true
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            memory: 1Gi
        ports:
        - containerPort: 9100
          name: metrics
      volumes:
      - name: config
        configMap:
          name: dacm-config
      - name: tls
        secret:
          secretName: dacm-tls
          defaultMode: 256
      terminationGracePeriodSeconds: 10
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-deconflict-0-of-2
  namespace: dacm
  labels:
    app: dacm-deconflict
    shard: 0-of-2
spec:
  replicas: 2
  selector:
    matchLabels:
      app: dacm-deconflict
      shard: 0-of-2
  template:
    metadata:
      labels:
        app: dacm-deconflict
        shard: 0-of-2
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: deconflict
        image: dacm:latest
        args:
        - deconflict
        - --shard
        - 0/2
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/deconflict.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/deconflict.key
        envFrom:
        - secretRef:
            name: dacm-secrets
        volumeMounts:
        - name: config
          mountPath: /etc/dacm/site.toml
          subPath: site.toml
        - name: tls
          mountPath: /etc/dacm/tls
          readOnly: true
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          readOnlyRootFilesystem: true
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            memory: 1Gi
        ports:
        - containerPort: 9100
          name: metrics
      volumes:
      - name: config
        configMap:
          name: dacm-config
      - name: tls
        secret:
          secretName: dacm-tls
          defaultMode: 256
      terminationGracePeriodSeconds: 10
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-deconflict-1-of-2
  namespace: dacm
  labels:
    app: dacm-deconflict
    shard: 1-of-2
spec:
  replicas: 2
  selector:
    matchLabels:
      app: dacm-deconflict
      shard: 1-of-2
  template:
    metadata:
      labels:
        app: dacm-deconflict
        shard: 1-of-2
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: deconflict
        image: dacm:latest
        args:
        - deconflict
        - --shard
        - 1/2
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/deconflict.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/deconflict.key
        envFrom:
        - secretRef:
            name: dacm-secrets
        volumeMounts:
        - name: config
          mountPath: /etc/dacm/site.toml
          subPath: site.toml
        - name: tls
          mountPath: /etc/dacm/tls
          readOnly: true
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          readOnlyRootFilesystem: true
          allowPrivilegeEscalation: false
          capabilities:
            drop:
            - ALL
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            memory: 1Gi
        ports:
        - containerPort: 9100
          name: metrics
      volumes:
      - name: config
        configMap:
          name: dacm-config
      - name: tls
        secret:
          secretName: dacm-tls
          defaultMode: 256
      terminationGracePeriodSeconds: 10
