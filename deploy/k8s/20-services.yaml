# Every service of one site; the trackers run two replicas (active and standby).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-router
  namespace: dacm
  labels:
    app: dacm-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app: dacm-router
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: dacm-router
      annotations:
        prometheus.io/scrape: 'false'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: router
        image: dacm:latest
        args:
        - router
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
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
        - containerPort: 7447
          protocol: TCP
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
apiVersion: v1
kind: Service
metadata:
  name: dacm-router
  namespace: dacm
spec:
  selector:
    app: dacm-router
  ports:
  - port: 7447
    targetPort: 7447
    protocol: TCP
    name: p7447
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-ingest
  namespace: dacm
  labels:
    app: dacm-ingest
spec:
  replicas: 1
  selector:
    matchLabels:
      app: dacm-ingest
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: dacm-ingest
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: ingest
        image: dacm:latest
        args:
        - ingest
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/ingest.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/ingest.key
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
        - containerPort: 30010
          protocol: UDP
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
apiVersion: v1
kind: Service
metadata:
  name: dacm-ingest
  namespace: dacm
spec:
  selector:
    app: dacm-ingest
  ports:
  - port: 30010
    targetPort: 30010
    protocol: UDP
    name: p30010
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dacm-tracker
  namespace: dacm
  labels:
    app: dacm-tracker
spec:
  replicas: 2
  selector:
    matchLabels:
      app: dacm-tracker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: dacm-tracker
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: tracker
        image: dacm:latest
        args:
        - tracker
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
  name: dacm-deconflict
  namespace: dacm
  labels:
    app: dacm-deconflict
spec:
  replicas: 2  # active and hot standby (services/deconflict/failover.py): both run, one commands
  selector:
    matchLabels:
      app: dacm-deconflict
  template:
    metadata:
      labels:
        app: dacm-deconflict
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: deconflict
        image: dacm:latest
        args:
        - deconflict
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
  name: dacm-api
  namespace: dacm
  labels:
    app: dacm-api
spec:
  replicas: 1
  selector:
    matchLabels:
      app: dacm-api
  strategy:
    type: Recreate
  template:
    metadata:
      labels:
        app: dacm-api
      annotations:
        prometheus.io/scrape: 'true'
        prometheus.io/port: '9100'
    spec:
      containers:
      - name: api
        image: dacm:latest
        args:
        - api
        - --metrics-port
        - '9100'
        env:
        - name: DACM_CONFIG
          value: /etc/dacm/site.toml
        - name: DACM_ZENOH__TLS__CERT
          value: /etc/dacm/tls/api.pem
        - name: DACM_ZENOH__TLS__KEY
          value: /etc/dacm/tls/api.key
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
        - name: data
          mountPath: /var/lib/dacm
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
        - containerPort: 8080
          protocol: TCP
        - containerPort: 9100
          name: metrics
        readinessProbe:
          httpGet:
            path: /v1/health
            port: 8080
          periodSeconds: 5
      volumes:
      - name: config
        configMap:
          name: dacm-config
      - name: tls
        secret:
          secretName: dacm-tls
          defaultMode: 256
      - name: data
        persistentVolumeClaim:
          claimName: dacm-api-data
      terminationGracePeriodSeconds: 10
---
apiVersion: v1
kind: Service
metadata:
  name: dacm-api
  namespace: dacm
spec:
  selector:
    app: dacm-api
  ports:
  - port: 8080
    targetPort: 8080
    protocol: TCP
    name: p8080
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dacm-api-data
  namespace: dacm
spec:
  accessModes:
  - ReadWriteOnce
  resources:
    requests:
      storage: 1Gi
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dacm-router-clients
  namespace: dacm
spec:
  podSelector:
    matchLabels:
      app: dacm-router
  policyTypes:
  - Ingress
  ingress:
  - from:
    - podSelector: {}
    ports:
    - port: 7447
      protocol: TCP
