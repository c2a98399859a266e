// ksapr — KS-APR localizer for Unity (generated for scene "{{SCENE}}" by ksapr {{KSAPR_VERSION}}).
// Camera frame → APR (Unity Inference Engine / Sentis, ONNX opset <= 15) → pose-based retrieval →
// OpenCVForUnity SIFT + BFMatcher knnMatch(k=2) + ratio test → keyframe iff good matches >= gamma →
// OnPose(world pose).  Non-keyframes are bridged by the AR session's tracking (ARFoundation camera
// pose, paper Fig. 5): world_T_camera = world_T_keyframe · (session_T_keyframe)^-1 · session_T_camera.
// Put this on a GameObject; assign the model (model.onnx imported as a ModelAsset), the AR camera
// transform and a frame source (see README.md in the bundle).
using System;
using System.Collections.Generic;
using System.IO;
using OpenCVForUnity.CoreModule;
using OpenCVForUnity.Features2dModule;
using OpenCVForUnity.ImgcodecsModule;
using OpenCVForUnity.ImgprocModule;
using OpenCVForUnity.UnityIntegration;
using Unity.InferenceEngine;
using UnityEngine;
using UnityEngine.Events;

namespace KsApr
{
    [Serializable] public class PoseEvent : UnityEvent<Vector3, Quaternion, bool> { }

    public class KsAprLocalizer : MonoBehaviour
    {
        [Header("Bundle (StreamingAssets/KSAPR/{{SCENE}})")]
        public string sceneFolder = "KSAPR/{{SCENE}}";
        public ModelAsset modelAsset;               // model.onnx, imported by Inference Engine / Sentis
        public BackendType backend = BackendType.GPUCompute;
        [Header("KS-APR parameters (defaults: the database's)")]
        public float dTh = {{D_TH}}f;
        public int gamma = {{GAMMA}};
        public float ratio = {{RATIO}}f;
        [Header("AR session camera (ARFoundation); null = no bridging")]
        public Transform arCamera;
        public PoseEvent OnPose = new PoseEvent();  // (position, rotation, isKeyframe) in Unity's frame

        const int InputH = {{INPUT_H}}, InputW = {{INPUT_W}};        // model input (RGB in [0,1])
        const string PreprocessRule = "{{PREPROCESS_RULE}}";         // resize | resize_short_center_crop
        const int ShortSide = {{SHORT_SIDE}};
        const int FeatResize = {{FEAT_RESIZE}}, FeatCrop = {{FEAT_CROP}};

        KsAprDatabase db;
        Worker worker;
        SIFT sift;
        DescriptorMatcher matcher;
        Matrix4x4 worldFromSession = Matrix4x4.identity;
        bool anchored;

        void Start()
        {
            string dir = Path.Combine(Application.streamingAssetsPath, sceneFolder);
            // On Android StreamingAssets live inside the APK: read them with UnityWebRequest instead.
            db = KsAprDatabase.Load(File.ReadAllBytes(Path.Combine(dir, "database.ksdb")));
            worker = new Worker(ModelLoader.Load(modelAsset), backend);
            sift = SIFT.create();
            matcher = DescriptorMatcher.create(DescriptorMatcher.BRUTEFORCE);
        }

        void OnDestroy()
        {
            worker?.Dispose();
        }

        /// Process one camera frame (RGBA texture).  Returns true for a keyframe.
        public bool ProcessFrame(Texture2D frame)
        {
            var rgba = new Mat(frame.height, frame.width, CvType.CV_8UC4);
            OpenCVMatUtils.Texture2DToMat(frame, rgba);
            double[] pose = RunApr(rgba);                        // x y z qw qx qy qz, camera-to-world
            double[] t = { pose[0], pose[1], pose[2] }, q = { pose[3], pose[4], pose[5], pose[6] };
            int j = KsAprRetrieval.Retrieve(db.Positions, db.Rotations, t, q, dTh);
            bool keyframe = j >= 0 && GoodMatches(rgba, j) >= gamma;
            rgba.Dispose();
            if (keyframe)
            {
                PoseConversion.DatasetToUnity(t, q, db.CameraAxes, out Vector3 p, out Quaternion r);
                if (arCamera != null)
                {
                    worldFromSession = Matrix4x4.TRS(p, r, Vector3.one) * arCamera.localToWorldMatrix.inverse;
                    anchored = true;
                }
                OnPose.Invoke(p, r, true);
            }
            else if (anchored && arCamera != null)
            {
                Matrix4x4 m = worldFromSession * arCamera.localToWorldMatrix;
                OnPose.Invoke(m.GetColumn(3), m.rotation, false);
            }
            return keyframe;
        }

        double[] RunApr(Mat rgba)
        {
            var rgb = new Mat();
            Imgproc.cvtColor(rgba, rgb, Imgproc.COLOR_RGBA2RGB);
            Mat input = new Mat();
            if (PreprocessRule == "resize")
            {
                Imgproc.resize(rgb, input, new Size(InputW, InputH), 0, 0, Imgproc.INTER_AREA);
            }
            else
            {
                double s = (double)ShortSide / Math.Min(rgb.rows(), rgb.cols());
                var scaled = new Mat();
                Imgproc.resize(rgb, scaled, new Size(Math.Round(rgb.cols() * s), Math.Round(rgb.rows() * s)), 0, 0, Imgproc.INTER_AREA);
                int y0 = (scaled.rows() - InputH) / 2, x0 = (scaled.cols() - InputW) / 2;
                input = new Mat(scaled, new OpenCVForUnity.CoreModule.Rect(x0, y0, InputW, InputH)).clone();
                scaled.Dispose();
            }
            var pixels = new byte[InputH * InputW * 3];
            input.get(0, 0, pixels);
            var chw = new float[3 * InputH * InputW];
            for (int i = 0; i < InputH * InputW; i++)
                for (int c = 0; c < 3; c++)
                    chw[c * InputH * InputW + i] = pixels[3 * i + c] / 255f;
            using (var tensor = new Tensor<float>(new TensorShape(1, 3, InputH, InputW), chw))
            {
                worker.Schedule(tensor);
            }
            var output = worker.PeekOutput("pose") as Tensor<float>;
            float[] o = output.DownloadToArray();
            rgb.Dispose(); input.Dispose();
            return new double[] { o[0], o[1], o[2], o[3], o[4], o[5], o[6] };
        }

        int GoodMatches(Mat rgba, int j)
        {
            Mat query = FeatureImage(rgba);
            Mat stored = Imgcodecs.imdecode(new MatOfByte(db.ImageBytes(j)), Imgcodecs.IMREAD_GRAYSCALE);
            var kq = new MatOfKeyPoint(); var ks = new MatOfKeyPoint();
            Mat dq = new Mat(), ds = new Mat();
            sift.detectAndCompute(query, new Mat(), kq, dq);
            sift.detectAndCompute(stored, new Mat(), ks, ds);    // the paper's path: SIFT on the stored image
            var knn = new List<MatOfDMatch>();
            if (dq.rows() > 0 && ds.rows() > 1) matcher.knnMatch(dq, ds, knn, 2);
            int good = 0;
            foreach (MatOfDMatch m in knn)
            {
                DMatch[] pair = m.toArray();
                if (pair.Length == 2 && pair[0].distance < ratio * pair[1].distance) good++;
            }
            query.Dispose(); stored.Dispose(); dq.Dispose(); ds.Dispose();
            return good;
        }

        static Mat FeatureImage(Mat rgba)
        {
            var gray = new Mat(); var small = new Mat();
            Imgproc.cvtColor(rgba, gray, Imgproc.COLOR_RGBA2GRAY);
            Imgproc.resize(gray, small, new Size(FeatResize, FeatResize), 0, 0, Imgproc.INTER_AREA);
            int o = (FeatResize - FeatCrop) / 2;
            Mat crop = new Mat(small, new OpenCVForUnity.CoreModule.Rect(o, o, FeatCrop, FeatCrop)).clone();
            gray.Dispose(); small.Dispose();
            return crop;
        }
    }
}
