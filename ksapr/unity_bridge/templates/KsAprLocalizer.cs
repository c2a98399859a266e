// ksapr — KS-APR localizer for Unity (bundle of scene "{{SCENE}}", ksapr {{KSAPR_VERSION}}).
// The frame loop never blocks: TrySubmit(frame) returns at once (false while a frame is in flight, so
// frames are dropped, never queued); the APR is scheduled on the GPU with Inference Engine / Sentis and
// read back asynchronously; in "fast" mode the query SIFT runs on a worker thread meanwhile; when both
// are done, retrieval + match + ratio + γ run on the worker thread and OnResult fires on the main thread
// (from Update).  Parameters come from database.ksdb and manifest.json (KsAprConfig); the inspector
// fields override them only when set (>= 0).  Non-keyframes are bridged by the AR session's tracking:
// world_T_camera = world_T_keyframe · (session_T_keyframe)⁻¹ · session_T_camera.
//
// Vendor documents each call follows:
//  - Inference Engine 2.x manual, "Read output from a model asynchronously" (Schedule, PeekOutput,
//    Tensor.ReadbackRequest, IsReadbackRequestDone, DownloadToArray) and "Get output from a model"
//    (PeekOutput is owned by the worker: do not Dispose it; rescheduling overwrites it).
//  - OpenCV for Unity 3.x class reference: UnityIntegration.OpenCVMatUtils.Texture2DToMat (the texture's
//    rows arrive bottom-up unless flip is requested: we pass flipAfter = true so row 0 is the image top,
//    as in the Python reference), CoreModule.Mat (a Mat is not shared between threads here: the worker
//    thread gets its own clone of the frame), Features2dModule.SIFT, DescriptorMatcher.knnMatch.
using System;
using System.IO;
using System.Threading.Tasks;
using OpenCVForUnity.CoreModule;
using OpenCVForUnity.UnityIntegration;
using Unity.InferenceEngine;
using UnityEngine;
using UnityEngine.Events;

namespace KsApr
{
    [Serializable] public class ResultEvent : UnityEvent<FrameResult> { }
    [Serializable] public class PoseEvent : UnityEvent<Vector3, Quaternion, bool> { }

    public class KsAprLocalizer : MonoBehaviour
    {
        [Header("Bundle (StreamingAssets/KSAPR/{{SCENE}})")]
        public string sceneFolder = "KSAPR/{{SCENE}}";
        public ModelAsset modelAsset;                 // model.onnx, imported by Inference Engine / Sentis
        public BackendType backend = BackendType.GPUCompute;
        public string mode = "fast";                  // "fast" (device path) or "paper" (the paper's sequential path)
        [Header("Overrides (< 0: the database's value)")]
        public float dThOverride = -1f;
        public int gammaOverride = -1;
        public float ratioOverride = -1f;
        [Header("AR session camera (ARFoundation); null = no bridging")]
        public Transform arCamera;
        public ResultEvent OnResult = new ResultEvent();  // every processed frame, with reason and stage ms
        public PoseEvent OnPose = new PoseEvent();         // (position, rotation, isKeyframe) in Unity's frame

        KsAprDatabase db;
        KsAprPipeline pipeline;
        Worker worker;
        Matrix4x4 worldFromSession = Matrix4x4.identity;
        bool anchored;

        // The frame in flight (at most one).
        bool busy;
        string inflightName;
        Tensor<float> output;                 // PeekOutput: owned by the worker
        Task<Mat> querySift;                  // fast mode: query descriptors, computed on a worker thread
        Mat inflightFrame;                    // the worker thread's own copy of the frame
        Task<FrameResult> verifying;
        System.Diagnostics.Stopwatch clock;
        FrameResult pending;

        public bool Busy { get { return busy; } }

        void Start()
        {
            string dir = Path.Combine(Application.streamingAssetsPath, sceneFolder);
            // On Android StreamingAssets live inside the APK: read them with UnityWebRequest instead.
            try
            {
                db = KsAprDatabase.Load(File.ReadAllBytes(Path.Combine(dir, "database.ksdb")));
                var cfg = KsAprConfig.FromBundle(db, File.ReadAllText(Path.Combine(dir, "manifest.json")));
                if (dThOverride >= 0) cfg.DTh = dThOverride;
                if (gammaOverride >= 0) cfg.Gamma = gammaOverride;
                if (ratioOverride >= 0) cfg.Ratio = ratioOverride;
                pipeline = new KsAprPipeline(db, cfg, mode);
            }
            catch (KsAprFormatException e) { Debug.LogError("KS-APR: the database is unusable — " + e.Message); enabled = false; return; }
            worker = new Worker(ModelLoader.Load(modelAsset), backend);
        }

        void OnDestroy()
        {
            worker?.Dispose();
            pipeline?.Dispose();
        }

        /// Submit a camera frame (RGBA texture).  Never blocks; false if a frame is still in flight (dropped).
        public bool TrySubmit(Texture2D frame, string name = "")
        {
            if (busy || pipeline == null) return false;
            busy = true;
            inflightName = name;
            clock = System.Diagnostics.Stopwatch.StartNew();
            pending = new FrameResult { Name = name };
            var rgba = new Mat(frame.height, frame.width, CvType.CV_8UC4);
            OpenCVMatUtils.Texture2DToMat(frame, rgba, true);
            var w = System.Diagnostics.Stopwatch.StartNew();
            float[] chw = pipeline.AprInput(rgba, true);
            pending.Ms["apr_preprocess"] = KsAprPipeline.Ms(w);
            using (var input = new Tensor<float>(new TensorShape(1, 3, pipeline.Cfg.InputH, pipeline.Cfg.InputW), chw))
                worker.Schedule(input);
            output = worker.PeekOutput(pipeline.Cfg.OutputName) as Tensor<float>;
            output.ReadbackRequest();                       // asynchronous GPU → CPU copy
            inflightFrame = rgba;
            if (mode == "fast")
            {
                Mat own = rgba.clone();                     // the worker thread's own Mat
                querySift = Task.Run(() =>
                {
                    var fw = System.Diagnostics.Stopwatch.StartNew();
                    using (Mat fi = pipeline.FeatureImage(own, true))
                    {
                        double pre = KsAprPipeline.Ms(fw);
                        fw.Restart();
                        Mat d = pipeline.QueryDescriptors(fi);
                        lock (pending) { pending.Ms["feature_preprocess"] = pre; pending.Ms["query_features"] = KsAprPipeline.Ms(fw); }
                        own.Dispose();
                        return d;
                    }
                });
            }
            return true;
        }

        void Update()
        {
            if (!busy) return;
            if (verifying == null)
            {
                if (!output.IsReadbackRequestDone()) return;  // poll, never wait
                float[] o = output.DownloadToArray();         // ready: does not block now
                lock (pending) pending.Ms["apr"] = KsAprPipeline.Ms(clock) - pending.Ms["apr_preprocess"];
                double[] pose = { o[0], o[1], o[2], o[3], o[4], o[5], o[6] };
                Mat frame = inflightFrame;
                Task<Mat> q = querySift;
                verifying = Task.Run(() =>
                {
                    Func<Mat> desc = q != null ? () => q.Result : (Func<Mat>)null;  // fast: the SIFT thread's (already running)
                    return pipeline.Verify(inflightName, pose, () => pipeline.FeatureImage(frame, true), desc, pending);
                });
                return;
            }
            if (!verifying.IsCompleted) return;
            FrameResult r = verifying.Result;
            r.Ms["total"] = KsAprPipeline.Ms(clock);
            inflightFrame.Dispose();
            verifying = null; querySift = null; busy = false;
            Deliver(r);
        }

        void Deliver(FrameResult r)
        {
            OnResult.Invoke(r);
            if (r.Keyframe)
            {
                PoseConversion.DatasetToUnity(r.T, r.Q, db.CameraAxes, out Vector3 p, out Quaternion q);
                if (arCamera != null)
                {
                    worldFromSession = Matrix4x4.TRS(p, q, Vector3.one) * arCamera.localToWorldMatrix.inverse;
                    anchored = true;
                }
                OnPose.Invoke(p, q, true);
            }
            else if (anchored && arCamera != null)
            {
                Matrix4x4 m = worldFromSession * arCamera.localToWorldMatrix;
                OnPose.Invoke(m.GetColumn(3), m.rotation, false);
            }
        }
    }
}
